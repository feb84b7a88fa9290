"""Handling: Algorithm 1 and the strategies it is compared with.

Algorithm 1 (the paper): with r the negative-influence proportion (eq. 12),
    r = sum |I_neg| / (sum |I_neg| + sum I_pos),
keep the set as it is when r <= alpha; otherwise remove the negatives one by one, most negative
first, recomputing r after each removal, until r <= alpha. Mild negatives are kept for generality.
Zero influences count as positive with no weight; ties are broken by position (stable order).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

STRATEGIES = ("algorithm1", "remove-all-negative", "top-k")


@dataclass
class Handling:
    """Which demonstrations (or groups) a strategy removes, in removal order."""

    removed: np.ndarray
    n_total: int
    r_before: float
    r_after: float
    strategy: str
    alpha: float | None = None

    @property
    def kept(self) -> np.ndarray:
        """Boolean mask of the kept items."""
        mask = np.ones(self.n_total, dtype=bool)
        mask[self.removed] = False
        return mask


def negative_proportion(influence: np.ndarray) -> float:
    """r of eq. 12; 0 when nothing is negative (including an empty set)."""
    influence = np.asarray(influence, dtype=np.float64)
    neg = -influence[influence < 0].sum()
    pos = influence[influence > 0].sum()
    return float(neg / (neg + pos)) if neg > 0 else 0.0


def removal_order(influence: np.ndarray) -> np.ndarray:
    """Indices of the negative influences, most negative first (stable for ties)."""
    influence = np.asarray(influence, dtype=np.float64)
    negatives = np.flatnonzero(influence < 0)
    return negatives[np.argsort(influence[negatives], kind="stable")]


def algorithm1(influence: np.ndarray, alpha: float = 0.10) -> Handling:
    """The paper's Algorithm 1 on a vector of influences (positive helpful, negative bad)."""
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
    influence = np.asarray(influence, dtype=np.float64)
    order = removal_order(influence)
    r_before = negative_proportion(influence)
    pos = influence[influence > 0].sum()
    # r after removing the j most negative, j = 0..len(order), without a Python loop over removals.
    # Suffix sums, accumulated from the mildest negative up, so no cancellation hides a tiny one.
    magnitudes = -influence[order]
    remaining_neg = np.concatenate([np.cumsum(magnitudes[::-1])[::-1], [0.0]])
    denominator = remaining_neg + pos
    r = np.divide(
        remaining_neg, denominator, out=np.zeros_like(remaining_neg), where=denominator > 0
    )
    r[-1] = 0.0  # every negative removed
    count = int(np.argmax(r <= alpha))
    removed = order[:count]
    return Handling(removed, len(influence), r_before, float(r[count]), "algorithm1", alpha)


def remove_all_negative(influence: np.ndarray) -> Handling:
    """Remove every demonstration with negative influence (what Algorithm 1 avoids)."""
    order = removal_order(influence)
    return Handling(
        order, len(influence), negative_proportion(influence), 0.0, "remove-all-negative"
    )


def top_k(influence: np.ndarray, k: int) -> Handling:
    """Remove the k lowest influences (negative or not), lowest first."""
    influence = np.asarray(influence, dtype=np.float64)
    if k < 0:
        raise ValueError(f"k must be non-negative, got {k}")
    removed = np.argsort(influence, kind="stable")[: min(k, len(influence))]
    kept = np.ones(len(influence), dtype=bool)
    kept[removed] = False
    return Handling(
        removed,
        len(influence),
        negative_proportion(influence),
        negative_proportion(influence[kept]),
        "top-k",
    )


def algorithm1_with_verdicts(
    influence: np.ndarray, alpha: float, keep: np.ndarray, remove: np.ndarray
) -> Handling:
    """Algorithm 1 after a teacher's verdicts: the items in ``remove`` (a boolean mask) go first,
    most negative first; those in ``keep`` are never removed; of the rest, the most negative
    are removed until r of what remains falls to ``alpha``, or no unjudged negative is left
    (kept negatives can hold r above alpha). ``r_before`` is r of the whole set."""
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
    influence = np.asarray(influence, dtype=np.float64)
    keep, remove = np.asarray(keep, dtype=bool), np.asarray(remove, dtype=bool)
    if (keep & remove).any():
        raise ValueError("an item cannot be both kept and removed")
    order = removal_order(influence)
    taken = order[remove[order]]
    taken = np.concatenate([taken, np.flatnonzero(remove & (influence >= 0))])
    candidates = order[~keep[order] & ~remove[order]]
    remaining = influence[~remove]
    pos = remaining[remaining > 0].sum()
    kept_neg = -influence[order[keep[order]]].sum()
    # As in algorithm1: suffix sums from the mildest candidate up, plus the kept negatives.
    magnitudes = -influence[candidates]
    remaining_neg = kept_neg + np.concatenate([np.cumsum(magnitudes[::-1])[::-1], [0.0]])
    denominator = remaining_neg + pos
    r = np.divide(
        remaining_neg, denominator, out=np.zeros_like(remaining_neg), where=denominator > 0
    )
    below = r <= alpha
    count = int(np.argmax(below)) if below.any() else len(candidates)
    removed = np.concatenate([taken, candidates[:count]]).astype(int)
    return Handling(
        removed, len(influence), negative_proportion(influence), float(r[count]), "algorithm1",
        alpha,
    )


def handle(
    influence: np.ndarray, strategy: str = "algorithm1", alpha: float = 0.10, k: int | None = None
) -> Handling:
    """Dispatch on the strategy name."""
    if strategy == "algorithm1":
        return algorithm1(influence, alpha)
    if strategy == "remove-all-negative":
        return remove_all_negative(influence)
    if strategy == "top-k":
        if k is None:
            raise ValueError("the top-k strategy needs k")
        return top_k(influence, k)
    raise ValueError(f"unknown strategy {strategy!r}; expected one of {STRATEGIES}")


def group_influence(
    influence: np.ndarray, groups: np.ndarray, how: str = "sum"
) -> tuple[np.ndarray, np.ndarray]:
    """Aggregate per-demonstration influences per group (episode).

    ``sum`` is the default: to first order the effect of removing a whole episode is the sum of its
    demonstrations' influences, so sums keep eq. 11's meaning; ``mean`` ignores episode length.
    Returns (group labels in first-appearance order, aggregated influence).
    """
    inverse, labels = pd.factorize(np.asarray(groups))
    sums = np.bincount(
        inverse, weights=np.asarray(influence, dtype=np.float64), minlength=len(labels)
    )
    if how == "mean":
        sums = sums / np.bincount(inverse, minlength=len(labels))
    elif how != "sum":
        raise ValueError(f"unknown aggregation {how!r}; expected 'sum' or 'mean'")
    return np.asarray(labels), sums


def rows_of_groups(groups: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Boolean mask of the rows whose group is in ``labels``."""
    return np.isin(np.asarray(groups), np.asarray(labels))


def handle_groups(
    scores: np.ndarray,
    groups: np.ndarray | None,
    strategy: str = "algorithm1",
    alpha: float = 0.10,
    k: int | None = None,
    aggregate: str = "sum",
) -> tuple[Handling, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """A strategy on per-row scores, or with ``groups`` (a label per row) on per-group
    aggregates, removing whole groups. Returns (handling, kept-row mask, group labels, group
    scores); the last two are None without groups."""
    if groups is None:
        handling = handle(scores, strategy, alpha, k)
        return handling, handling.kept, None, None
    labels, group_scores = group_influence(scores, groups, aggregate)
    handling = handle(group_scores, strategy, alpha, k)
    kept_rows = ~rows_of_groups(groups, labels[handling.removed])
    return handling, kept_rows, labels, group_scores
