"""The default: choose the detector and how much to remove by the teacher's evidence.

The one signal a user can trust is the teacher's reference set, so the choice is made on it and on
nothing fitted to any benchmark:

1. The reference set is split (seeded, by whole episodes when it has them) into an anchor part,
   which the detectors use as their reference, and a validation part, which nothing is fitted to.
2. One cross-validation against the anchor part (:mod:`demoscrub.detectors.crossval`) gives every
   candidate's scores: the in-sample ``residual``, the trimmed re-fit's ``refit-residual``, the
   held-out ``cv-residual``, with episodes the pooled ``cv-episode`` and ``cv-combined``
   (:mod:`demoscrub.detectors.pooled`), and for the Nao imitation layout the policy-free
   ``kinematic`` consistency of key joints and angles (:mod:`demoscrub.detectors.kinematic`)
   and ``kinematic+cv``, the smaller of it and ``cv-residual``, each as a share of its tolerance;
   with episodes of several frames the lag detector ``temporal``
   (:mod:`demoscrub.detectors.temporal`) and ``temporal+cv`` likewise, and the careless
   operators' ``jitter`` (:mod:`demoscrub.detectors.jitter`) and ``jitter+cv``; with several
   camera views of a moment ``views``, ``views+cv`` and ``cv-moment``
   (:mod:`demoscrub.detectors.views`), a view the others contradict removed by every proposal;
   on request the policy-free ``cv-forest`` (:mod:`demoscrub.detectors.forest`), a random
   forest's own cross-validation against the same anchor part. The residual candidates'
   tolerances assume Gaussian action errors (the chi-square rule); the teacher's own
   demonstrations say how heavy the tail of correct demonstrations' losses really is: a policy
   of the same kind derived on the anchor part alone predicts the validation part, and where
   those held-out losses are more heavy-tailed than the rule assumes (rare poses of real
   motion), every residual tolerance is widened by the ratio (:func:`teacher_tail`,
   ``--outlier-rule teacher``, the default). A demonstration the policy fits as well as it fits
   the teacher's own is then not proposed for removal. On the benchmark's small real-motion
   ``mocap`` sets this cut what clean sets lose from 15.5 % to 1.25 % and raised the precision
   of removal from 0.56 to 0.77; on generated ``sessions`` sets it recovered less of the PCR
   gap with errors present (0.39 against 0.56; benchmarks/README.md, session 10).
3. Every candidate, handled by Algorithm 1 at each alpha of the grid (and removing nothing),
   proposes a set to remove. Each distinct proposal gets a policy re-fitted without it (warm
   started from theta_hat, the same ridge penalty, ``refit_max_iter`` L-BFGS iterations), scored
   by its mean loss on the validation part.
4. The choice is the proposal that removes the fewest demonstrations among those whose validation
   loss is within one standard error (of the paired per-demonstration differences) of the best:
   removing a demonstration has to earn its place, so a teacher loses as little as the evidence
   allows. The error is clustered by validation episode when there are enough of them: the frames
   of one episode err together, and on the benchmark's small clean ``sessions`` set (seed 0) a
   re-fit without 2 random demonstrations moved the validation loss by 1-3 row-level standard
   errors.

:func:`choose_gated` and :func:`choose_confirmed` are stricter rules, judged against this one by
``benchmarks/auto_choice.py`` and not taken: they keep clean sets cleaner and give up part of the
policy's gain where errors are present (benchmarks/README.md, "How `auto` chooses").
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.base import Scores, positive
from demoscrub.detectors.crossval import (
    DEFAULT_FOLDS,
    FOLD_MAX_ITER,
    CrossvalOptions,
    cv_residual,
    fold_assignment,
    held_out_losses,
)
from demoscrub.detectors.forest import cv_forest
from demoscrub.detectors.jitter import jitter_scores
from demoscrub.detectors.kinematic import applies, kinematic_scores
from demoscrub.detectors.pooled import episode_scores
from demoscrub.detectors.residual import (
    demonstration_losses,
    outlier_tolerance,
    residual_scores,
    tail_scale,
)
from demoscrub.detectors.temporal import MAX_SHIFT, frame_lags, threshold
from demoscrub.detectors.temporal import applies as has_frames
from demoscrub.detectors.views import (
    agreement_scores,
    contradictions,
    moment_scores,
    moments,
)
from demoscrub.errors import DemoscrubError
from demoscrub.fits import fit_all
from demoscrub.handling import handle_groups, negative_proportion
from demoscrub.policies.fit import fresh_model, policy_l2, refit_model
from demoscrub.policies.io import TrainedPolicy
from demoscrub.progress import progress_bar

DEFAULT_CANDIDATES = (
    "residual", "refit-residual", "cv-residual", "cv-episode", "cv-combined", "kinematic",
    "kinematic+cv", "temporal", "temporal+cv", "jitter", "jitter+cv", "views", "views+cv",
    "cv-moment",
)
#: Every candidate ``auto`` can weigh. The forest's two only when asked for: with ``cv-forest``
#: among the defaults, `auto` removed 223 of 720 rows where 145 were misleading (precision 0.43,
#: against 167 and 0.53 without it) and 18 % of clean sets (12 % without) on the benchmark's
#: real-motion ``mocap`` sets, whose frames recur under many cameras as real multi-camera
#: recordings' do; ``cv-forest+cv`` (the smaller share of the forest's and the policy's
#: tolerance) removed up to 72 of 720 rows from clean ``sessions`` sets (benchmarks/README.md,
#: "How auto chooses").
CANDIDATES = (*DEFAULT_CANDIDATES, "cv-forest", "cv-forest+cv")
#: The candidates whose zero point is a residual loss tolerance, which the teacher's tail widens.
WIDENED = (
    "residual", "refit-residual", "cv-residual", "cv-combined", "kinematic+cv", "temporal+cv",
    "jitter+cv", "views+cv", "cv-moment", "cv-forest+cv",
)
#: How ``auto`` sets the residual candidates' loss tolerance: ``teacher`` widens the chi-square
#: rule to the tail of the teacher's own held-out losses (:func:`teacher_tail`), ``gaussian``
#: keeps the chi-square rule alone (``auto`` through session 9).
OUTLIER_RULES = ("teacher", "gaussian")
#: The least validation demonstrations a choice is made on; fewer and cv-residual is used as is.
MIN_VALIDATION = 10
#: The paper's alpha, used when there is too little reference data to choose one.
PAPER_ALPHA = 0.10
#: The scores reported when removing nothing is chosen (and the fallback's detector).
RANKING_WHEN_NONE = "cv-residual"
#: How far below the other scores the rows the camera views contradict are put: while one of
#: them is left, r stays above 100/101, so Algorithm 1 at any alpha up to 0.99 removes them all.
CONTRADICTED_MARGIN = 100.0


@dataclass(frozen=True)
class AutoOptions:
    """``candidates`` (detector names), the ``alphas`` of Algorithm 1 each is handled with, the
    ``validation_share`` of the reference set held out, the L-BFGS budget of each proposal's
    re-fit, ``group_by`` (``"episode"`` when whole episodes are removed), the cross-validation's
    ``folds``, the forward passes' ``batch_size`` and the ``workers`` re-fits run at once
    (default :func:`~demoscrub.fits.default_workers`; the choice does not depend on it) and the
    ``outlier_rule`` of the residual candidates (:data:`OUTLIER_RULES`)."""

    candidates: tuple[str, ...] = DEFAULT_CANDIDATES
    alphas: tuple[float, ...] = (0.05, 0.10, 0.20)
    validation_share: float = 0.5
    refit_max_iter: int = FOLD_MAX_ITER
    group_by: str | None = None
    folds: int = DEFAULT_FOLDS
    batch_size: int = 8192
    workers: int | None = None
    outlier_rule: str = "teacher"

    def __post_init__(self) -> None:
        if self.outlier_rule not in OUTLIER_RULES:
            raise DemoscrubError(f"unknown outlier rule {self.outlier_rule!r}; expected one of "
                                 f"{', '.join(OUTLIER_RULES)}")
        unknown = [c for c in self.candidates if c not in CANDIDATES]
        if unknown or not self.candidates:
            raise DemoscrubError(
                f"unknown candidate {unknown[0] if unknown else '(none)'!r}; expected some of "
                f"{', '.join(CANDIDATES)}"
            )
        if not all(0 <= a <= 1 for a in self.alphas) or not self.alphas:
            raise DemoscrubError(f"alphas must lie in [0, 1], got {self.alphas}")
        if not 0 < self.validation_share < 1:
            raise DemoscrubError(
                f"validation_share must lie in (0, 1), got {self.validation_share}"
            )
        positive("refit_max_iter", self.refit_max_iter)
        positive("batch_size", self.batch_size)
        if self.workers is not None:
            positive("workers", self.workers)

    def crossval(self) -> CrossvalOptions:
        """The cross-validation's options."""
        return CrossvalOptions(
            folds=self.folds, batch_size=self.batch_size, workers=self.workers
        )


def split_reference(reference: DemoSet, share: float, seed: int) -> tuple[DemoSet, DemoSet]:
    """(anchor, validation): ``share`` of the reference set's episodes (rows without episodes)
    held out, dealt with a seeded random order."""
    folds = max(2, round(1 / share))
    if reference.episodes is not None and len(np.unique(reference.episodes)) < folds:
        reference = reference.subset(np.arange(len(reference)))
        reference.episodes = None  # too few episodes to hold whole ones out: split the rows
    fold = fold_assignment(reference, folds, seed)
    validation = fold == 0
    return reference.subset(~validation), reference.subset(validation)


def validation_clusters(validation: DemoSet) -> np.ndarray | None:
    """The validation episodes as clusters of the standard error, when there are at least
    :data:`MIN_VALIDATION` of them; otherwise None (rows taken as independent)."""
    if validation.episodes is None or len(np.unique(validation.episodes)) < MIN_VALIDATION:
        return None
    return validation.episodes


def removal(scores: np.ndarray, alpha: float, labels: np.ndarray | None) -> np.ndarray:
    """Boolean mask of the rows Algorithm 1 at ``alpha`` removes (whole groups with labels)."""
    return ~handle_groups(scores, labels, "algorithm1", alpha)[1]


class CandidateScores(dict):
    """Every candidate's scores by name, the ``tolerance_scale`` their loss tolerances were
    widened by (:func:`~demoscrub.detectors.residual.tail_scale`; 1 without validation rows) and
    the rows the camera views ``contradicted`` (:func:`~demoscrub.detectors.views.contradictions`;
    None when there are none, or ``views`` is not a candidate) with their ``agreement`` scores,
    and the ``rough`` rows, of episodes beyond ``jitter``'s tolerance (None without frames)."""

    tolerance_scale: float = 1.0
    contradicted: np.ndarray | None = None
    agreement: np.ndarray | None = None
    rough: np.ndarray | None = None


def contradicted_first(values: np.ndarray, contradicted: np.ndarray,
                       agreement: np.ndarray) -> np.ndarray:
    """``values`` with the ``contradicted`` rows put below all the others, in the order of their
    views' disagreement (``agreement``): at least :data:`CONTRADICTED_MARGIN` times the total
    magnitude of the rest (plus one), so that Algorithm 1 removes all of them before any other
    row, and the rest as ``values`` rank them."""
    floor = CONTRADICTED_MARGIN * (np.abs(values[~contradicted]).sum() + 1.0)
    share = agreement / agreement[contradicted].min()
    return np.where(contradicted, -floor * (1.0 + share), values)


def alpha_removing_only(values: np.ndarray, contradicted: np.ndarray) -> float:
    """The alpha at which Algorithm 1 on :func:`contradicted_first` scores stops right after the
    ``contradicted`` rows: r of the rest, with room for the rounding of its sums."""
    return min(1.0, negative_proportion(values[~contradicted]) * (1 + 1e-9) + 1e-15)


def teacher_tail(
    policy: TrainedPolicy, anchor: DemoSet, validation: DemoSet, options: AutoOptions, seed: int
) -> float:
    """:func:`~demoscrub.detectors.residual.tail_scale` of the validation part's losses under a
    policy of the same kind derived on the anchor part alone: how heavy-tailed the held-out
    losses of correct demonstrations are, judged on the teacher's own, with nothing the
    training set's errors could have taught (1 when the policy cannot be rebuilt)."""
    model = fresh_model(policy.module, anchor.states, anchor.actions, l2=policy_l2(policy),
                        seed=seed)
    if model is None:
        return 1.0
    losses = demonstration_losses(model, validation.states, validation.actions,
                                  options.batch_size)
    return tail_scale(losses, anchor.action_dim)


def candidate_scores(
    policy: TrainedPolicy,
    train: DemoSet,
    anchor: DemoSet,
    options: AutoOptions,
    seed: int,
    quiet: bool,
    validation: DemoSet | None = None,
) -> CandidateScores:
    """Every candidate's scores, from one cross-validation against ``anchor``. With
    ``validation`` (reference demonstrations no fit sees), the loss tolerances of the residual
    candidates are widened to the tail the teacher's own held-out losses show
    (:func:`teacher_tail`; module docstring, step 2)."""
    held = held_out_losses(policy, train, anchor, options.crossval(), seed=seed, quiet=quiet)
    widen = validation is not None and not set(WIDENED).isdisjoint(options.candidates)
    scale = teacher_tail(policy, anchor, validation, options, seed) if widen else 1.0
    row_tolerance = scale * outlier_tolerance(held.losses[held.kept], train.action_dim)
    row = row_tolerance - held.losses
    residual, residual_tolerance = residual_scores(policy.module, train,
                                                   batch_size=options.batch_size)
    scores = {
        "residual": residual + (scale - 1) * residual_tolerance,
        "refit-residual": held.refit_scores + (scale - 1) * held.refit_tolerance,
        "cv-residual": row,
    }
    has_episodes = train.episodes is not None and len(np.unique(train.episodes)) < len(train)
    if has_episodes:
        pooled, _ = episode_scores(held.losses, train.episodes)
        scores["cv-episode"] = pooled
        scores["cv-combined"] = np.minimum(row, pooled)
    if applies(train):
        kinematic, tolerance = kinematic_scores(train.states, train.actions)
        scores["kinematic"] = kinematic
        # Either the angles cannot explain the key joints or the policy cannot predict them:
        # both as the share of their own tolerance, so that neither's units decide.
        scores["kinematic+cv"] = np.minimum(kinematic / tolerance, row / row_tolerance)
    codes = moments(train)
    contradicted = rough = None
    if codes is not None:
        agreement, agreement_tolerance = agreement_scores(train.actions, codes)
        contradicted = contradictions(agreement, agreement_tolerance, codes)
        scores["views"] = agreement
        # Both in units of the loss; where the views agree the row keeps its own score: views
        # agreeing exactly have no slack (tau_v 0), and the minimum would leave Algorithm 1 no
        # positive mass, so that it removed every row beyond the residual tolerance.
        scores["views+cv"] = np.where(agreement < 0, np.minimum(agreement, row), row)
        scores["cv-moment"] = np.minimum(row, moment_scores(held.losses, codes)[0])
    if has_frames(train):
        predictions = policy.predict(train.states, filtered=False)
        lag, _ = frame_lags(train, predictions)
        scores["temporal"] = lag
        scores["temporal+cv"] = np.minimum(lag / threshold(MAX_SHIFT), row / row_tolerance)
        jitter, rough_tolerance = jitter_scores(train, predictions)
        scores["jitter"], rough = jitter, jitter < 0
        scores["jitter+cv"] = np.minimum(jitter / max(rough_tolerance, np.finfo(float).tiny),
                                         row / row_tolerance)
    if {"cv-forest", "cv-forest+cv"} & set(options.candidates):
        forest = cv_forest(policy, train, anchor, options.crossval(), seed=seed, quiet=quiet)
        scores["cv-forest"] = forest.score
        scores["cv-forest+cv"] = np.minimum(
            forest.score / forest.diagnostics["tolerance"], row / row_tolerance
        )
    chosen = CandidateScores({name: scores[name] for name in options.candidates if name in scores})
    chosen.tolerance_scale, chosen.rough = scale, rough
    if contradicted is not None and contradicted.any() and "views" in options.candidates:
        chosen.contradicted, chosen.agreement = contradicted, scores["views"]
    return chosen


def propose(
    scores: dict[str, np.ndarray], alphas, labels: np.ndarray | None, n: int,
    settled: np.ndarray | None = None,
) -> tuple[dict[tuple, list[tuple[str, float]]], dict[tuple, np.ndarray]]:
    """Every distinct removal the candidates propose at each alpha, and removing nothing (beyond
    the ``settled`` rows, which every proposal removes): per removal (the tuple of removed rows)
    the (detector, alpha) pairs proposing it, and its mask. A removal of every row is no
    proposal."""
    nothing = np.zeros(n, dtype=bool) if settled is None else settled.copy()
    key = tuple(np.flatnonzero(nothing))
    proposals: dict[tuple, list[tuple[str, float]]] = {key: [("none", 1.0)]}
    masks: dict[tuple, np.ndarray] = {key: nothing}
    for name, values in scores.items():
        for alpha in alphas:
            mask = removal(values, alpha, labels)
            if mask.all():
                continue
            key = tuple(np.flatnonzero(mask))
            proposals.setdefault(key, []).append((name, alpha))
            masks[key] = mask
    return proposals, masks


def _validation_losses(policy, train, keep, validation, options, l2) -> np.ndarray:
    module, _ = refit_model(
        policy.module, train.states[keep], train.actions[keep], l2=l2,
        max_iter=options.refit_max_iter,
    )
    return demonstration_losses(
        module, validation.states, validation.actions, options.batch_size
    )


def standard_error(difference: np.ndarray, clusters: np.ndarray | None) -> float:
    """Standard error of the mean of ``difference``, cluster-robust over ``clusters`` (the
    validation episodes: frames of one episode err together, and treating them as independent
    would make a re-fit's noise look like evidence)."""
    n = len(difference)
    if n < 2:
        return 0.0
    if clusters is None:
        return float(difference.std(ddof=1) / np.sqrt(n))
    _, index = np.unique(clusters, return_inverse=True)
    g = index.max() + 1
    if g < 2:
        return float(difference.std(ddof=1) / np.sqrt(n))
    residual = np.bincount(index, weights=difference - difference.mean(), minlength=g)
    return float(np.sqrt(g / (g - 1) * (residual**2).sum()) / n)


def choose(
    losses: dict[tuple, np.ndarray],
    removed: dict[tuple, int],
    clusters: np.ndarray | None = None,
) -> tuple:
    """The proposal removing the fewest rows among those within one standard error of the best
    mean validation loss (paired differences, clustered by ``clusters``)."""
    best = min(losses, key=lambda key: losses[key].mean())
    within = []
    for key, values in losses.items():
        difference = values - losses[best]
        if difference.mean() <= standard_error(difference, clusters):
            within.append(key)
    return min(within, key=lambda key: (removed[key], losses[key].mean()))


def choose_tiered(
    losses: dict[tuple, np.ndarray],
    removed: dict[tuple, int],
    preferred: list[tuple],
    clusters: np.ndarray | None = None,
) -> tuple:
    """:func:`choose` among the ``preferred`` proposals (removing nothing among them), unless
    :func:`choose` over all of them picks another that beats that choice by more than one
    standard error (paired, clustered): removing rows the preferred tolerances keep has to earn
    its place."""
    first = choose({k: losses[k] for k in preferred}, removed, clusters)
    overall = choose(losses, removed, clusters)
    if overall == first:
        return first
    difference = losses[first] - losses[overall]
    return overall if difference.mean() > standard_error(difference, clusters) else first


def half_splits(units: np.ndarray, splits: int, seed: int) -> list[np.ndarray]:
    """``splits`` seeded random halvings of the validation rows, by whole ``units`` (episodes,
    or rows): masks of the first half, each the same size up to one unit."""
    _, index = np.unique(units, return_inverse=True)
    g = index.max() + 1
    rng = np.random.default_rng(seed)
    return [np.isin(index, rng.permutation(g)[: g // 2]) for _ in range(splits)]


def choose_confirmed(
    losses: dict[tuple, np.ndarray],
    removed: dict[tuple, int],
    clusters: np.ndarray | None = None,
    *,
    splits: int = 5,
    seed: int = 0,
) -> tuple:
    """:func:`choose` on one half of the validation rows, confirmed on the other: a removal chosen
    on one half stands only if it lowers the other half's mean loss against removing nothing
    (the key ``()``), else that half chooses nothing. Both halves of ``splits`` seeded halvings
    (by cluster when given) choose; the result is the median of the 2 x ``splits`` choices
    ordered by rows removed (the lower one of the middle two). The best of many proposals on the
    same rows looks better than it is; a half it was not chosen on does not share that luck."""
    n = len(losses[()])
    units = clusters if clusters is not None else np.arange(n)
    if len(np.unique(units)) < 4:
        return choose(losses, removed, clusters)
    picks = []
    for first in half_splits(units, splits, seed):
        for part in (first, ~first):
            sub = None if clusters is None else clusters[part]
            key = choose({k: v[part] for k, v in losses.items()}, removed, sub)
            if key != () and (losses[()][~part] - losses[key][~part]).mean() <= 0:
                key = ()
            picks.append(key)
    picks.sort(key=lambda key: (removed[key], losses[key].mean()))
    return picks[(len(picks) - 1) // 2]


def significance_bound(proposals: int, level: float = 0.05) -> float:
    """The one-sided Bonferroni bound in standard errors: a gain beyond it from any of
    ``proposals`` removals happens by chance with probability at most ``level``."""
    return NormalDist().inv_cdf(1 - level / max(1, proposals))


def choose_gated(
    losses: dict[tuple, np.ndarray],
    removed: dict[tuple, int],
    clusters: np.ndarray | None = None,
    level: float = 0.05,
    bound: float | None = None,
) -> tuple:
    """:func:`choose` among the removals whose gain over removing nothing (the key ``()``)
    exceeds ``bound`` standard errors (default :func:`significance_bound` at ``level``);
    removing nothing when none does."""
    none = losses[()]
    bound = significance_bound(len(losses) - 1, level) if bound is None else bound
    earned = {}
    for key, values in losses.items():
        gain = none - values
        if key == () or gain.mean() > bound * standard_error(gain, clusters):
            earned[key] = values
    return choose(earned, removed, clusters)


def _rough_kept(rough: np.ndarray | None, removed: np.ndarray, episodes) -> dict:
    """How many ``rough`` rows (and their episodes) the chosen removal keeps: what a teacher
    should hear of careless operators whose removal did not earn its place."""
    if rough is None:
        return {}
    kept = rough & ~removed
    return {"rough_kept_rows": int(kept.sum()),
            "rough_kept_episodes": int(len(np.unique(np.asarray(episodes)[kept])))}


def auto(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: AutoOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """The chosen candidate's scores; ``diagnostics["chosen"]`` names it (``"none"`` when removing
    nothing is chosen, and the rows are then ranked by :data:`RANKING_WHEN_NONE`, named by
    ``diagnostics["scored_by"]``), ``diagnostics["alpha"]`` is the chosen alpha and
    ``diagnostics["candidates"]`` every proposal's validation loss (module docstring). With fewer
    than 2 x :data:`MIN_VALIDATION` reference demonstrations there is nothing to choose on:
    ``cv-residual`` at the paper's alpha, with a warning."""
    options = options or AutoOptions()
    reference = train.check_compatible(reference)
    start = time.perf_counter()
    anchor, validation = split_reference(reference, options.validation_share, seed)
    if len(validation) < MIN_VALIDATION or len(anchor) < MIN_VALIDATION:
        fallback = cv_residual(policy, train, reference, options.crossval(), seed=seed,
                               quiet=quiet)
        fallback.diagnostics |= {
            "chosen": RANKING_WHEN_NONE,
            "scored_by": RANKING_WHEN_NONE,
            "alpha": PAPER_ALPHA,
            "warnings": [
                f"{len(reference)} reference demonstrations are too few to hold out "
                f"{MIN_VALIDATION} for choosing the detector: used cv-residual at alpha "
                f"{PAPER_ALPHA} (give more, or choose with --detector and --alpha)"
            ],
        }
        return fallback
    scores = candidate_scores(policy, train, anchor, options, seed, quiet,
                              validation if options.outlier_rule == "teacher" else None)
    labels = train.labels(options.group_by) if options.group_by else None
    scale, rough = scores.tolerance_scale, scores.rough
    settled = scores.contradicted if labels is None else None
    if settled is not None:  # the views prove these wrong: every proposal removes them
        scores = {name: contradicted_first(values, settled, scores.agreement)
                  for name, values in scores.items()}
    proposals, masks = propose(scores, options.alphas, labels, len(train), settled)
    l2 = policy_l2(policy)
    with progress_bar("choosing the detector (re-fits)", len(masks), quiet) as bar:
        each = fit_all(
            lambda mask: _validation_losses(policy, train, ~mask, validation, options, l2),
            list(masks.values()), options.workers, done=bar.advance,
        )
    losses = dict(zip(masks, each, strict=True))
    removed = {key: int(mask.sum()) for key, mask in masks.items()}
    chosen_key = choose(losses, removed, validation_clusters(validation))
    name, alpha = proposals[chosen_key][0]
    # Nothing earning its removal says nothing about which ranking is right: the rows are then
    # ranked by the held-out residual, the detector used when there is nothing to choose on.
    scored_by = name if name != "none" else (
        RANKING_WHEN_NONE if RANKING_WHEN_NONE in scores else next(iter(scores))
    )
    if name == "none" and settled is not None:
        alpha = alpha_removing_only(scores[scored_by], settled)
    table = [
        {
            "detector": detector,
            "alpha": a,
            "n_removed": removed[key],
            "validation_loss": float(losses[key].mean()),
        }
        for key in masks
        for detector, a in proposals[key]
    ]
    diagnostics = {
        "chosen": name,
        "scored_by": scored_by,
        "alpha": alpha,
        "n_removed_chosen": removed[chosen_key],
        "candidates": table,
        "n_anchor": len(anchor),
        "n_validation": len(validation),
        "refits": len(masks),
        "tolerance_scale": scale,
        "n_contradicted": 0 if settled is None else int(settled.sum()),
        **_rough_kept(rough, masks[chosen_key], train.episodes),
        "n_negative": int((scores[scored_by] < 0).sum()),
        "seconds": {"total": time.perf_counter() - start},
    }
    return Scores(scores[scored_by], diagnostics)
