"""The library's front door: derive a policy, score demonstrations, handle them.

train, ref = read_demoset("train.csv"), read_demoset("ref.csv")
policy, report = fit_policy(train, "mlp", seed=0)
scores = detect("cv-residual", policy, train, ref)
outcome = clean(train, ref, policy="mlp")          # all three steps, Algorithm 1 at alpha 0.10
improved = outcome.improved(train)

The command line only parses, calls these and prints: every default it applies lives here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from torch import nn

from demoscrub.data.decisions import Decisions
from demoscrub.data.demoset import DemoSet
from demoscrub.detectors import DEFAULT_DETECTOR, Scores, detect, get_detector
from demoscrub.detectors.paper import compute_influence
from demoscrub.errors import DemoscrubError
from demoscrub.handling import (
    Handling,
    algorithm1_with_verdicts,
    group_influence,
    handle_groups,
    rows_of_groups,
)
from demoscrub.policies.derivation import DerivationReport
from demoscrub.policies.fit import default_l2, derivation_for, fit_policy
from demoscrub.policies.io import TrainedPolicy
from demoscrub.policies.limiting_filter import LimitingFilter

#: The paper's threshold of the negative proportion r.
PAPER_ALPHA = 0.10


@dataclass
class CleanResult:
    """Scores, the handling decision (per row, or per group when grouped), and the improved set."""

    policy: TrainedPolicy
    derivation: DerivationReport | None
    scores: Scores
    alpha: float
    handling: Handling
    kept_rows: np.ndarray
    group_labels: np.ndarray | None = None
    group_scores: np.ndarray | None = None
    #: With a teacher's verdicts: what Algorithm 1 alone would have done.
    without_verdicts: Handling | None = None

    def improved(self, train: DemoSet) -> DemoSet:
        return train.subset(self.kept_rows)


def default_grouping(train: DemoSet) -> str | None:
    """How demonstrations are handled when the user does not say: whole episodes when the set
    comes from an episodic data set (robomimic, LeRobot, Minari: an episode is what those tools
    keep or drop), single demonstrations for tables."""
    return "episode" if train.episodes is not None and train.layout != "table" else None


def item_keys(train: DemoSet, labels: np.ndarray | None = None) -> np.ndarray:
    """The ids a teacher's verdicts name items by: each demonstration's id (its row number
    when the set has no ids), or with ``labels`` (grouped) each group's label, as strings."""
    if labels is not None:
        return np.asarray([str(v) for v in labels])
    if train.ids is not None:
        return np.asarray([str(v) for v in train.ids])
    return np.asarray([str(i) for i in range(len(train))])


def handle_scores(
    train: DemoSet,
    scores: np.ndarray,
    *,
    strategy: str = "algorithm1",
    alpha: float = 0.10,
    k: int | None = None,
    group_by: str | None = None,
    aggregate: str = "sum",
    decisions: Decisions | None = None,
) -> tuple[Handling, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Apply a handling strategy to per-row scores, or to per-episode sums when grouped.

    With a teacher's ``decisions`` (Algorithm 1 only) a kept item is never removed, a removed
    one always is, and Algorithm 1 decides the rest (:func:`algorithm1_with_verdicts`).
    Returns (handling, kept-row mask, group labels, group scores)."""
    groups = None if group_by is None else train.labels(group_by)
    if decisions is None:
        return handle_groups(scores, groups, strategy, alpha, k, aggregate)
    if strategy != "algorithm1":
        raise DemoscrubError(f"a teacher's verdicts apply to algorithm1, not to {strategy}")
    labels, item_scores = (None, scores) if groups is None else group_influence(
        scores, groups, aggregate
    )
    unit = "demonstration" if groups is None else "episode"
    keep, remove = decisions.masks(item_keys(train, labels), unit)
    handling = algorithm1_with_verdicts(item_scores, alpha, keep, remove)
    if groups is None:
        return handling, handling.kept, None, None
    kept_rows = ~rows_of_groups(groups, labels[handling.removed])
    return handling, kept_rows, labels, item_scores


def clean(
    train: DemoSet,
    reference: DemoSet,
    policy: str | TrainedPolicy | nn.Module = "mlp",
    *,
    detector: str = DEFAULT_DETECTOR,
    detector_options: dict[str, Any] | None = None,
    strategy: str = "algorithm1",
    alpha: float | None = None,
    k: int | None = None,
    group_by: str | None = "default",
    aggregate: str = "sum",
    seed: int = 0,
    l2: float | None = None,
    limiting_filter: LimitingFilter | None = None,
    max_iter: int = 1000,
    quiet: bool = True,
    decisions: Decisions | None = None,
) -> CleanResult:
    """Derive the policy (unless given), score every demonstration with ``detector`` and handle
    the scores.

    ``alpha=None`` takes the alpha the ``auto`` detector chose on the held-out reference set
    (0.10, the paper's, with any other detector). ``seed`` seeds the derivation and the
    detector's random choices. ``group_by="default"``
    handles whole episodes for episodic data sets and single rows for tables
    (:func:`default_grouping`); ``None`` always handles single rows. A teacher's ``decisions``
    (from ``demoscrub review``) override Algorithm 1 on the items they judge; ``without_verdicts``
    then holds what Algorithm 1 alone would do. Removing every demonstration is refused: it means
    the reference set shows another task. A policy derived here is polished to its minimum only
    for a detector that differentiates it (:func:`demoscrub.policies.fit.derivation_for`).
    """
    reference = train.check_compatible(reference)
    if group_by == "default":
        group_by = default_grouping(train)
    derivation = None
    if not isinstance(policy, TrainedPolicy):
        policy, derivation = fit_policy(
            train, policy, l2=l2, seed=seed, limiting_filter=limiting_filter,
            max_iter=max_iter, quiet=quiet, **derivation_for(get_detector(detector).needs_gradient),
        )
    options = dict(detector_options or {})
    if detector == "auto":
        options.setdefault("group_by", group_by)
    scores = detect(detector, policy, train, reference, seed=seed, quiet=quiet, **options)
    if alpha is None:
        alpha = scores.diagnostics.get("alpha", PAPER_ALPHA)
    handling, kept_rows, labels, group_scores = handle_scores(
        train,
        scores.score,
        strategy=strategy,
        alpha=alpha,
        k=k,
        group_by=group_by,
        aggregate=aggregate,
    )
    without = None
    if decisions is not None:
        without = handling
        handling, kept_rows, labels, group_scores = handle_scores(
            train, scores.score, strategy=strategy, alpha=alpha, group_by=group_by,
            aggregate=aggregate, decisions=decisions,
        )
    if not kept_rows.any():
        raise DemoscrubError(
            "every demonstration would be removed (all scores negative); "
            "check that the reference set shows the same task"
        )
    return CleanResult(
        policy, derivation, scores, alpha, handling, kept_rows, labels, group_scores, without
    )


__all__ = [
    "CleanResult",
    "clean",
    "compute_influence",
    "default_grouping",
    "default_l2",
    "detect",
    "fit_policy",
    "handle_scores",
    "item_keys",
]
