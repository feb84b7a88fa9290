"""What the teacher reviews: demonstrations or episodes ranked by score, with what Algorithm 1
would remove (pure functions on arrays)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from demoscrub.data.demoset import DemoSet
from demoscrub.errors import DemoscrubError
from demoscrub.pipeline import handle_scores, item_keys


@dataclass(frozen=True)
class ReviewItem:
    """One item under review: a demonstration, or a whole episode."""

    key: str
    score: float
    rows: np.ndarray
    proposed: bool
    episode: str | None = None
    why: str = ""


@dataclass(frozen=True)
class ReviewSet:
    """The ranked items (most negative first) and the numbers the page heads them with.

    ``flagged_rows`` marks the frames the score timelines mark: the demonstrations Algorithm 1
    removes (by demonstration), or an episode's negative frames (by episode, where Algorithm 1
    removes whole episodes)."""

    items: tuple[ReviewItem, ...]
    unit: str
    detector: str
    alpha: float
    r_before: float
    r_after: float
    row_scores: np.ndarray
    flagged_rows: np.ndarray

    @property
    def n_proposed(self) -> int:
        return sum(item.proposed for item in self.items)

    def index_of(self) -> dict[str, int]:
        """Item key -> its position in the ranking."""
        return {item.key: i for i, item in enumerate(self.items)}


def rank_items(
    train: DemoSet,
    scores: np.ndarray,
    *,
    alpha: float = 0.10,
    group_by: str | None = None,
    aggregate: str = "sum",
    detector: str = "",
    reasons: np.ndarray | None = None,
) -> ReviewSet:
    """Rank ``train``'s demonstrations (or, with ``group_by="episode"``, its episodes) by score,
    most negative first (ties in data order), and mark what Algorithm 1 at ``alpha`` removes;
    with per-row ``reasons`` (``auto``'s, ``""`` for a kept row) each item says why (an
    episode: its rows' reasons, each once, in row order)."""
    scores = np.asarray(scores, dtype=np.float64)
    handling, kept_rows, labels, group_scores = handle_scores(
        train, scores, alpha=alpha, group_by=group_by, aggregate=aggregate
    )
    proposed = ~handling.kept
    episodes = None if train.episodes is None else np.asarray(train.episodes)
    if labels is None:
        item_scores, keys = scores, item_keys(train)
        rows = [np.array([i]) for i in range(len(train))]
        episode_of = [None] * len(train) if episodes is None else [str(e) for e in episodes]
        flagged = ~kept_rows
        unit = "demonstration"
    else:
        item_scores, keys = group_scores, item_keys(train, labels)
        inverse, _ = pd.factorize(train.labels(group_by))
        by_group = np.argsort(inverse, kind="stable")
        rows = np.split(by_group, np.cumsum(np.bincount(inverse, minlength=len(labels)))[:-1])
        episode_of = [str(k) for k in keys]
        flagged = scores < 0
        unit = "episode"
    why = [""] * len(rows) if reasons is None else [
        "; ".join(dict.fromkeys(str(r) for r in np.asarray(reasons)[part] if r)) for part in rows
    ]
    order = np.argsort(item_scores, kind="stable")
    items = tuple(
        ReviewItem(str(keys[i]), float(item_scores[i]), rows[i], bool(proposed[i]), episode_of[i],
                   why[i])
        for i in order
    )
    return ReviewSet(
        items, unit, detector, float(alpha), handling.r_before, handling.r_after, scores, flagged
    )


def reasons_from_table(table: pd.DataFrame) -> np.ndarray | None:
    """The ``why`` column of a table written by ``influence`` with ``auto`` (None without it),
    empty where a row is kept."""
    if "why" not in table.columns:
        return None
    return table["why"].fillna("").astype(str).to_numpy(dtype=object)


def scores_from_table(table: pd.DataFrame, train: DemoSet, source: str) -> np.ndarray:
    """The per-demonstration scores of a table written by ``influence`` (``row``, ``id``,
    ``score``), checked against ``train``: one finite score per row, ids matching."""
    if "score" not in table.columns:
        raise DemoscrubError(f"{source}: no 'score' column (expected the output of influence)")
    if len(table) != len(train):
        raise DemoscrubError(
            f"{source}: {len(table)} scores for the {len(train)} demonstrations of {train.source}"
        )
    rows = table["row"].to_numpy() if "row" in table.columns else np.arange(len(train))
    if not np.array_equal(rows, np.arange(len(train))):
        raise DemoscrubError(f"{source}: the 'row' column is not 0, 1, ..., {len(train) - 1}")
    if "id" in table.columns and train.ids is not None:
        given, expected = table["id"].astype(str).to_numpy(), item_keys(train)
        wrong = np.flatnonzero(given != expected)
        if wrong.size:
            raise DemoscrubError(
                f"{source}: row {wrong[0]} scores id {given[wrong[0]]!r} but {train.source} "
                f"has {expected[wrong[0]]!r} there; the scores belong to another set"
            )
    scores = pd.to_numeric(table["score"], errors="coerce").to_numpy(dtype=np.float64)
    bad = np.flatnonzero(~np.isfinite(scores))
    if bad.size:
        raise DemoscrubError(f"{source}: row {bad[0]}: score {table['score'].iloc[bad[0]]!r} "
                             "is not a finite number")
    return scores
