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
   and ``kinematic+cv``, the smaller of it and ``cv-residual``, each as a share of its tolerance,
   and ``sides``, rows that fit better with left and right exchanged
   (:mod:`demoscrub.detectors.sides`), and ``sides+cv`` likewise;
   with episodes of several frames the lag detector ``temporal``
   (:mod:`demoscrub.detectors.temporal`, its zero point set by the teacher's frames of the
   anchor part) and ``temporal+cv`` likewise, and the careless
   operators' ``jitter`` (:mod:`demoscrub.detectors.jitter`) and ``jitter+cv``; with several
   camera views of a moment ``views``, ``views+cv`` and ``cv-moment``
   (:mod:`demoscrub.detectors.views`), a view the others contradict removed by every proposal,
   and every loss candidate judging a row by the median loss of its moment's views
   (``view_losses="moment"``): the views share the action, and a view the policy cannot read
   has a high loss of its own that the teacher's held-out loss gains from removing (on the
   benchmark's 23-view small clean ``mocap`` set the first round removed 245 correct views
   judging each view's own, 28 judging the moments'; benchmarks/README.md, session 18), and
   on the Nao layout flagging no moment whose angles fit the key joints its views saw
   (``acquit``, :func:`kinematic_acquittals`: a hard moment's loss is the policy's
   difficulty; the single-view glitch set at 8 % lost 1,016 correct views without it, 275
   with it; session 20);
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
   The kinematic candidates keep the chi-square rule, although it flags 7-12 % of the small
   sets' clean rows where it intends 2.5 % (widened by the teacher's own misfits,
   :func:`~demoscrub.detectors.kinematic.teacher_scale`, 0.4-3.0 %): with the widened one
   (``kinematic_rule="teacher"``) `auto`'s proposals were smaller, and on the small sets the
   precision of removal at 8 % went 0.755 -> 0.876 on ``sessions`` but 0.568 -> 0.462 on
   ``mocap`` (swaps and offsets no longer found), the PCR gap recovered over all sets 0.369 ->
   0.296 and 0.709 -> 0.641; offered both, the held-out reference chose the chi-square
   proposals (benchmarks/README.md, session 14).
3. Every candidate, handled by Algorithm 1 at each alpha of the grid (and removing nothing),
   proposes a set to remove. Each distinct proposal gets a policy re-fitted without it (warm
   started from theta_hat, the same ridge penalty, ``refit_max_iter`` L-BFGS iterations), scored
   on the validation part by the mean of log(1 + L / c) over its rows, L a row's mean squared
   action error and c the first round's theta_hat's median L there, kept for every round
   (:data:`CRITERIA`; the mean of L itself through session 14). A policy is judged by how
   many states it gets right; under the mean of L a few validation rows it gets far wrong
   whatever is removed outweighed many it gets a little more right, and on the benchmark's
   small sets the log criterion recovered more of the PCR gap (``sessions`` 0.37 -> 0.50,
   ``mocap`` 0.71 -> 0.83 over every kind and share; benchmarks/README.md, session 15).
   The re-fits are paused after :data:`RACE_ITER` iterations: one then more than
   :data:`RACE_BOUND` standard errors behind the best proposal stops there, out of the
   choice; the others go on as if never paused (:func:`refit_proposals`).
4. The choice is the proposal that removes the fewest demonstrations among those whose validation
   loss is within one standard error (of the paired per-demonstration differences) of the best,
   among those that beat removing nothing by :data:`GAIN_BOUND` standard errors (removing
   nothing when none does; ``gain_bound`` None: the one-standard-error rule alone, through
   session 16): removing a demonstration has to earn its place, so a teacher loses as little as
   the evidence allows. The error is clustered by validation episode when there are enough of
   them: the frames of one episode err together, and on the benchmark's small clean
   ``sessions`` set (seed 0) a re-fit without 2 random demonstrations moved the validation loss
   by 1-3 row-level standard errors. With ``placebos`` (on request) every such error also
   counts the re-fits' lottery: the first round re-fits that many removals of random rows (of
   sizes spread over the proposals', drawn from the rows no proposal removes), and the spread
   of their gains over removing nothing beyond their sampling error (:func:`lottery_variance`)
   is added, for each of the two re-fits compared, to the variance of every paired difference
   (:func:`comparison_error`).
5. A policy derived with many misleading demonstrations fits some of them well (a network
   memorises them), so one choice finds only part of them. While a choice removes something,
   and up to ``rounds`` rounds (3 by default), the choice is made again on the rows it keeps,
   with its re-fitted policy as theta_hat and the same reference split: a new cross-validation,
   new proposals, new re-fits. A later round is one more look at the same validation rows, so
   it must beat removing nothing more beyond chance (:func:`choose_gated`: by the one-sided
   Bonferroni bound over its proposals); a clean set, or one whose errors are gone, stops there
   with probability at least 0.95. A first round that removes nothing costs no second one.
   With placebos a later round needs the stricter of that bound (sampling error alone) and the
   first round's (with the lottery), not both at once: their product had stopped second rounds
   that found 40 more glitches on the ``sessions`` set at 32 % (benchmarks/README.md).

:func:`choose_gated` and :func:`choose_confirmed` are stricter rules, judged against this one by
``benchmarks/auto_choice.py`` and not taken: they keep clean sets cleaner and give up part of the
policy's gain where errors are present (benchmarks/README.md, "How `auto` chooses").
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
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
from demoscrub.detectors.kinematic import applies, misfit, scores_of_misfit, teacher_scale
from demoscrub.detectors.pooled import episode_scores
from demoscrub.detectors.residual import (
    demonstration_losses,
    outlier_tolerance,
    residual_scores,
    tail_scale,
)
from demoscrub.detectors.sides import side_ratios, side_scores, side_tolerance
from demoscrub.detectors.temporal import MAX_SHIFT, frame_lags, teacher_shift, threshold
from demoscrub.detectors.temporal import applies as has_frames
from demoscrub.detectors.views import (
    agreement_scores,
    contradictions,
    moment_median,
    moment_scores,
    moments,
)
from demoscrub.errors import DemoscrubError
from demoscrub.fits import fit_all
from demoscrub.handling import handle_groups, negative_proportion
from demoscrub.policies.derivation import LBFGS_CHUNK
from demoscrub.policies.fit import StagedRefit, fresh_model, policy_l2
from demoscrub.policies.io import TrainedPolicy
from demoscrub.progress import progress_bar

DEFAULT_CANDIDATES = (
    "residual", "refit-residual", "cv-residual", "cv-episode", "cv-combined", "kinematic",
    "kinematic+cv", "sides", "sides+cv", "temporal", "temporal+cv", "jitter", "jitter+cv",
    "views", "views+cv", "cv-moment",
)
#: ``sides`` and ``sides+cv`` joined the defaults in session 16: with the log criterion they
#: raised the PCR gap recovered over every kind and share of the small sets (``sessions`` 0.50
#: -> 0.54, ``mocap`` 0.83 -> 0.92, ``iid`` 0.735 -> 0.823), left clean sets as they were, and on
#: left/right swaps in single views of 23 (``per_view``) took recall from 0.13 to 0.48-0.64 at
#: precision 0.73-0.95; the price is a third more re-fits where the Nao layout applies and the
#: precision at 8 % on ``sessions`` (0.728 -> 0.674; benchmarks/README.md, session 16).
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
    "residual", "refit-residual", "cv-residual", "cv-combined", "kinematic+cv", "sides+cv",
    "temporal+cv", "jitter+cv", "views+cv", "cv-moment", "cv-forest+cv",
)
#: How ``auto`` sets the residual candidates' loss tolerance: ``teacher`` widens the chi-square
#: rule to the tail of the teacher's own held-out losses (:func:`teacher_tail`), ``gaussian``
#: keeps the chi-square rule alone (``auto`` through session 9).
OUTLIER_RULES = ("teacher", "gaussian")
#: What the loss candidates judge where camera views record each moment: ``moment``, the median
#: of the losses of its views (the action the moment shares); ``row``, each view's own. The
#: same two for what the kinematic candidates judge (``view_misfits``).
VIEW_LOSSES = ("moment", "row")
#: How a proposal's re-fit is judged on the validation part: ``log`` (the default), the mean of
#: log(1 + L / c) with L each row's mean squared action error and c the median L of theta_hat
#: there (:func:`criterion_losses`): linear in L below the teacher's typical error, logarithmic
#: far above it, so that a few validation rows the policy gets far wrong anyway cannot outweigh
#: many it gets a little more right; ``squared``, the mean of L (through session 14).
CRITERIA = ("log", "squared")
#: The least validation demonstrations a choice is made on; fewer and cv-residual is used as is.
MIN_VALIDATION = 10
#: The paper's alpha, used when there is too little reference data to choose one.
PAPER_ALPHA = 0.10
#: The scores reported when removing nothing is chosen (and the fallback's detector).
RANKING_WHEN_NONE = "cv-residual"
#: How far below the other scores the rows the camera views contradict are put: while one of
#: them is left, r stays above 100/101, so Algorithm 1 at any alpha up to 0.99 removes them all.
CONTRADICTED_MARGIN = 100.0
#: After how many of their L-BFGS iterations the proposals' re-fits are compared (a pause of the
#: optimiser that changes none of its iterations), and how far behind the best one, in standard
#: errors of the paired validation differences, a re-fit may be then and still be taken to the
#: end. Between this pause and 100 iterations a proposal came closer to the best by at most
#: 1.7 standard errors on the benchmark's small ``sessions`` and ``mocap`` sets and the
#: 10,000-row set of ``benchmarks/clean_stages.py`` (31 sets), and no choice changed at 3 or 4
#: (benchmarks/README.md, "Session 13: the proposals' re-fits raced").
RACE_ITER = LBFGS_CHUNK
RACE_BOUND = 4.0
#: The standard errors (paired, clustered) by which a first round's removal must beat removing
#: nothing on the validation rows. The one-standard-error rule alone compares the proposals with
#: the best of them, never with removing nothing: where nothing helps, the best of some 30
#: re-fits beats removing nothing by luck and a removal near it is taken. Two standard errors
#: (a gain that one proposal shows by chance about 2 % of the time) is weaker than the
#: Bonferroni bound of the later rounds, which on the generated sets gave up part of the gain.
#: On the small sets (one round, every proposal re-fitted: benchmarks/auto_choice.py), against
#: the rule alone, clean sets lost 0.19 % instead of 0.51 % (``sessions``) and 0.56 % instead of
#: 0.93 % (``mocap``), precision at 8 % rose 0.70 -> 0.81 and 0.66 -> 0.72, and the test PCR
#: stayed (29.05 against 28.82, 6.00 against 6.02; benchmarks/README.md, session 17).
GAIN_BOUND = 2.0
#: How many re-fits without random rows (placebos) the first round was measured with, beside the
#: proposals (``AutoOptions.placebos``, 0 by default: none). Which rows go moves a re-fit's
#: validation loss by chance, and the paired standard error of one re-fit against another does
#: not show it: on the benchmark's small clean ``mocap`` sets, re-fits without one random row or
#: 1-4 % of the rows, moments or episodes beat removing nothing by gains that spread by 1.7-1.9 of
#: those standard errors with one view and 1.6-2.7 with 23 (beyond 2 in up to 1 of 12 and 3 of 8
#: of them), where the rows' spread expects 1; on ``sessions`` by 0.85-1.16, never beyond 2
#: (``benchmarks/placebo_null.py``). The spread of the placebos' gains beyond their sampling
#: error, the re-fits' lottery (:func:`lottery_variance`), then counts in every comparison of the
#: choice (:func:`comparison_error`). The placebos are drawn from the rows no proposal removes:
#: drawn from every row, which errors a random removal takes moved its gain too, the lottery grew
#: with the errors' share and shut out real removals. Measured on the one-view ``mocap`` sets
#: (clean sets lose 1.30 -> 0.14 %, precision at 8 % 0.69 -> 0.72, the PCR gap over all sets 0.76
#: -> 0.87, recall at 32 % 0.73 -> 0.66); not the default, as on ``sessions`` it stopped the
#: second round of the 32 % glitch set, which found 40 more (PCR 28.7 -> 19.2; benchmarks/README.md,
#: session 19).
PLACEBOS = 8
#: The most memory (bytes) the paused re-fits of one round may hold, their L-BFGS histories
#: mostly; beyond it every re-fit runs to the end without a pause.
RACE_MEMORY = 2**30


@dataclass(frozen=True)
class AutoOptions:
    """``candidates`` (detector names), the ``alphas`` of Algorithm 1 each is handled with, the
    ``validation_share`` of the reference set held out, the L-BFGS budget of each proposal's
    re-fit, ``group_by`` (``"episode"`` when whole episodes are removed), the cross-validation's
    ``folds``, the forward passes' ``batch_size`` and the ``workers`` re-fits run at once
    (default :func:`~demoscrub.fits.default_workers`; the choice does not depend on it) and the
    ``outlier_rule`` of the residual candidates (:data:`OUTLIER_RULES`), the ``lag_rule`` of
    ``temporal``'s zero point (``teacher``: :func:`~demoscrub.detectors.temporal.teacher_shift`
    on the anchor part; ``gaussian``: the normal null alone, through session 12), the
    ``kinematic_rule`` of the kinematic candidates' tolerance (``gaussian``, the chi-square
    rule; ``teacher``: widened by :func:`~demoscrub.detectors.kinematic.teacher_scale` on every
    reference row, measured and not taken: module docstring), and the most
    ``rounds`` of choosing again on what a choice keeps (1: choose once, as through session
    11), the ``race_bound`` of :func:`refit_proposals` (None: every re-fit runs to the
    end), the validation ``criterion`` (:data:`CRITERIA`) and ``put_back``, the quantile of the
    teacher's held-out losses below which a chosen removal's rows go back
    (:func:`put_back_rows`; None or 0: none do), and the ``gain_bound``: the standard errors by
    which a first round's removal must beat removing nothing on the validation rows
    (:func:`choose_gated`; None: :func:`choose` alone, the one-standard-error rule), the
    ``view_losses`` of the loss candidates and the ``view_misfits`` of the kinematic ones
    (:data:`VIEW_LOSSES`), whether the loss candidates ``acquit`` the moments whose action fits
    their views' key joints (:func:`kinematic_acquittals`), and the first round's
    ``placebos``, re-fits without random rows whose spread counts in every comparison
    (:func:`placebo_masks`, :data:`PLACEBOS`; 0, the default: none)."""

    candidates: tuple[str, ...] = DEFAULT_CANDIDATES
    alphas: tuple[float, ...] = (0.05, 0.10, 0.20)
    validation_share: float = 0.5
    refit_max_iter: int = FOLD_MAX_ITER
    group_by: str | None = None
    folds: int = DEFAULT_FOLDS
    batch_size: int = 8192
    workers: int | None = None
    outlier_rule: str = "teacher"
    lag_rule: str = "teacher"
    kinematic_rule: str = "gaussian"
    rounds: int = 3
    race_bound: float | None = RACE_BOUND
    criterion: str = "log"
    put_back: float | None = None
    gain_bound: float | None = GAIN_BOUND
    view_losses: str = "moment"
    placebos: int = 0
    view_misfits: str = "row"
    acquit: bool = True

    def __post_init__(self) -> None:
        if self.outlier_rule not in OUTLIER_RULES:
            raise DemoscrubError(f"unknown outlier rule {self.outlier_rule!r}; expected one of "
                                 f"{', '.join(OUTLIER_RULES)}")
        for kind, rule in (("lag", self.lag_rule), ("kinematic", self.kinematic_rule)):
            if rule not in OUTLIER_RULES:
                raise DemoscrubError(f"unknown {kind} rule {rule!r}; expected one of "
                                     f"{', '.join(OUTLIER_RULES)}")
        for kind, rule in (("losses", self.view_losses), ("misfits", self.view_misfits)):
            if rule not in VIEW_LOSSES:
                raise DemoscrubError(f"unknown view {kind} {rule!r}; expected one of "
                                     f"{', '.join(VIEW_LOSSES)}")
        if self.criterion not in CRITERIA:
            raise DemoscrubError(f"unknown criterion {self.criterion!r}; expected one of "
                                 f"{', '.join(CRITERIA)}")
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
        positive("rounds", self.rounds)
        if self.race_bound is not None:
            positive("race_bound", self.race_bound)
        if self.gain_bound is not None and not self.gain_bound >= 0:
            raise DemoscrubError(f"gain_bound must be at least 0, got {self.gain_bound}")
        if self.put_back is not None and not 0 <= self.put_back < 1:
            raise DemoscrubError(f"put_back must lie in [0, 1), got {self.put_back}")
        if not isinstance(self.placebos, int) or self.placebos < 0:
            raise DemoscrubError(f"placebos must be a whole number at least 0, got "
                                 f"{self.placebos!r}")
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


def criterion_knee(
    policy: TrainedPolicy, validation: DemoSet, options: AutoOptions
) -> float | None:
    """c of the ``log`` criterion: the median validation loss of theta_hat (the policy before any
    re-fit), the teacher's typical error; None for ``squared``."""
    if options.criterion == "squared":
        return None
    losses = demonstration_losses(policy.module, validation.states, validation.actions,
                                  options.batch_size)
    return max(float(np.median(losses)), np.finfo(float).tiny)


def criterion_losses(losses: np.ndarray, knee: float | None) -> np.ndarray:
    """Each validation row's share of the criterion: its loss as is (``knee`` None, the squared
    criterion), else log(1 + loss / knee)."""
    return losses if knee is None else np.log1p(losses / knee)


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
    and the ``rough`` rows, of episodes beyond ``jitter``'s tolerance (None without frames), the
    kinematic check's ``misfit_squared`` (None off the Nao layout) and the widening of its
    tolerance, ``kinematic_scale``, ``sides``' z and tolerance (None without it), and how far
    the teacher's frames raised ``temporal``'s zero point, ``lag_shift``."""

    tolerance_scale: float = 1.0
    kinematic_scale: float = 1.0
    sides: tuple[np.ndarray, float] | None = None
    contradicted: np.ndarray | None = None
    agreement: np.ndarray | None = None
    rough: np.ndarray | None = None
    misfit_squared: np.ndarray | None = None
    lag_shift: float = 0.0
    acquitted: np.ndarray | None = None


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


def kinematic_acquittals(misfit_squared: np.ndarray, codes: np.ndarray,
                         scale: float) -> np.ndarray:
    """The rows whose moment's action fits the key joints its views saw: the median squared
    kinematic misfit of the moment's views (``codes``) within the kinematic tolerance of those
    medians (widened by ``scale``). The views' own cameras agree with the recorded
    angles there, so a high policy loss is the policy's difficulty, not a wrong action."""
    medians = moment_median(misfit_squared, codes)
    _, tolerance = scores_of_misfit(medians, scale)
    return medians <= tolerance


def acquit(values: np.ndarray, acquitted: np.ndarray | None) -> np.ndarray:
    """``values`` with the ``acquitted`` rows' scores raised to at least 0 (none flagged)."""
    return values if acquitted is None else np.where(acquitted, np.maximum(values, 0.0), values)


def candidate_scores(
    policy: TrainedPolicy,
    train: DemoSet,
    anchor: DemoSet,
    options: AutoOptions,
    seed: int,
    quiet: bool,
    validation: DemoSet | None = None,
    tolerance_scale: float | None = None,
    misfit_squared: np.ndarray | None = None,
    kinematic_scale: float | None = None,
    sides: tuple[np.ndarray, float] | None = None,
) -> CandidateScores:
    """Every candidate's scores, from one cross-validation against ``anchor``. With
    ``validation`` (reference demonstrations no fit sees), the loss tolerances of the residual
    candidates are widened to the tail the teacher's own held-out losses show
    (:func:`teacher_tail`; module docstring, step 2), or by ``tolerance_scale`` when given (a
    later round's: the teacher's tail does not depend on the training set); the kinematic
    check's squared misfits ``misfit_squared`` likewise (it needs no policy), and the widening
    of its tolerance to the tail of the teacher's own misfits (every reference row: anchor and
    validation), ``kinematic_scale``, and ``sides``' z of the rows with its tolerance (from
    every reference row). Where moments have camera views and ``options.view_losses`` is
    ``"moment"``, every loss candidate judges each row by its moment's median loss; with
    ``options.view_misfits`` ``"moment"`` the kinematic candidates its median squared misfit
    (``sides`` stays with each view: a swap is one image's). With views on the Nao layout and
    ``options.acquit``, the loss candidates (and the loss part of every combination) flag no
    row :func:`kinematic_acquittals` acquits."""
    held = held_out_losses(policy, train, anchor, options.crossval(), seed=seed, quiet=quiet)
    widen = validation is not None and not set(WIDENED).isdisjoint(options.candidates)
    scale = 1.0 if not widen else (
        teacher_tail(policy, anchor, validation, options, seed) if tolerance_scale is None
        else tolerance_scale
    )
    codes = moments(train)
    pooled = codes if options.view_losses == "moment" else None
    k = train.action_dim
    residual, residual_tolerance = residual_scores(policy.module, train,
                                                   batch_size=options.batch_size)
    held_losses = held.losses if pooled is None else moment_median(held.losses, pooled)
    row_tolerance = scale * outlier_tolerance(held_losses[held.kept], k)
    row = row_tolerance - held_losses
    acquitted = None
    nao = applies(train)
    teacher = [r for r in (anchor, validation) if r is not None]  # every reference row
    if nao:
        if misfit_squared is None:
            misfit_squared = misfit(train.states, train.actions) ** 2
        if kinematic_scale is None:
            kinematic_scale = (teacher_scale(*teacher) if options.kinematic_rule == "teacher"
                               else 1.0)
        if options.acquit and codes is not None:
            acquitted = kinematic_acquittals(misfit_squared, codes, kinematic_scale)
            row = acquit(row, acquitted)
    scores = {"cv-residual": row}
    for name, values, tolerance, typical in (
        ("residual", residual, residual_tolerance, slice(None)),
        ("refit-residual", held.refit_scores, held.refit_tolerance, held.kept),
    ):
        if pooled is None:
            scores[name] = values + (scale - 1) * tolerance
        else:  # the moments' median losses, against a tolerance of the medians
            losses = moment_median(tolerance - values, pooled)
            scores[name] = scale * outlier_tolerance(losses[typical], k) - losses
    has_episodes = train.episodes is not None and len(np.unique(train.episodes)) < len(train)
    if has_episodes:
        episode, _ = episode_scores(held_losses, train.episodes)
        scores["cv-episode"] = episode
        scores["cv-combined"] = np.minimum(row, episode)
    if nao:
        judged = (misfit_squared if codes is None or options.view_misfits == "row"
                  else moment_median(misfit_squared, codes))
        kinematic, tolerance = scores_of_misfit(judged, kinematic_scale)
        if {"sides", "sides+cv"} & set(options.candidates):
            if sides is None:
                ratios = [side_ratios(r.states, r.actions) for r in teacher if applies(r)]
                sides = (side_ratios(train.states, train.actions, squared=misfit_squared),
                         side_tolerance(np.concatenate(ratios) if ratios else np.zeros(0)))
            scores["sides"] = side_scores(*sides)
            scores["sides+cv"] = np.minimum(
                scores["sides"] / max(sides[1], np.finfo(float).tiny), row / row_tolerance)
        scores["kinematic"] = kinematic
        # Either the angles cannot explain the key joints or the policy cannot predict them:
        # both as the share of their own tolerance, so that neither's units decide.
        scores["kinematic+cv"] = np.minimum(kinematic / tolerance, row / row_tolerance)
    for name in ("residual", "refit-residual"):
        scores[name] = acquit(scores[name], acquitted)
    contradicted = rough = None
    shift = 0.0
    if codes is not None:
        agreement, agreement_tolerance = agreement_scores(train.actions, codes)
        contradicted = contradictions(agreement, agreement_tolerance, codes)
        scores["views"] = agreement
        # Both in units of the loss; where the views agree the row keeps its own score: views
        # agreeing exactly have no slack (tau_v 0), and the minimum would leave Algorithm 1 no
        # positive mass, so that it removed every row beyond the residual tolerance.
        scores["views+cv"] = np.where(agreement < 0, np.minimum(agreement, row), row)
        scores["cv-moment"] = acquit(np.minimum(row, moment_scores(held.losses, codes)[0]),
                                     acquitted)
    if has_frames(train):
        predictions = policy.predict(train.states, filtered=False)
        lag, _ = frame_lags(train, predictions)
        shift = teacher_shift(policy, anchor) if options.lag_rule == "teacher" else 0.0
        scores["temporal"] = lag + shift
        scores["temporal+cv"] = np.minimum((lag + shift) / (threshold(MAX_SHIFT) + shift),
                                           row / row_tolerance)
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
    chosen.misfit_squared, chosen.lag_shift = misfit_squared, shift
    chosen.kinematic_scale = 1.0 if kinematic_scale is None else kinematic_scale
    chosen.sides, chosen.acquitted = sides, acquitted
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


def behind(losses: np.ndarray, best: np.ndarray, clusters: np.ndarray | None) -> float:
    """How many standard errors (paired, clustered) the mean of ``losses`` is above ``best``'s."""
    difference = losses - best
    error = standard_error(difference, clusters)
    if error > 0:
        return float(difference.mean() / error)
    return np.inf if difference.mean() > 0 else 0.0


def _held_bytes(policy: TrainedPolicy, demos: DemoSet) -> int:
    """About what one paused re-fit holds: its L-BFGS history (two vectors per remembered step)
    and a float32 copy of the rows."""
    parameters = getattr(policy.module, "parameters", None)
    size = sum(p.numel() for p in parameters()) if parameters else 0
    return 4 * (110 * size + 2 * len(demos) * (demos.state_dim + demos.action_dim))


def refit_proposals(
    policy: TrainedPolicy, demos: DemoSet, masks: list[np.ndarray], validation: DemoSet,
    options: AutoOptions, done=None, knee: float | None = None,
) -> tuple[list[np.ndarray], list[object | None], list[bool]]:
    """Every proposal's re-fit without its ``masks`` rows (warm started from theta_hat, the same
    ridge penalty, ``options.refit_max_iter`` float32 L-BFGS iterations): the validation
    losses, the models and which re-fits stopped early. All are paused after
    :data:`RACE_ITER` iterations; one whose validation loss is then more than
    ``options.race_bound`` standard errors behind the best is not taken further (its losses
    are those at the pause, its model None), the rest continue to the end as if never paused.
    The first mask (removing nothing more) is always taken to the end; ``done`` is called as
    each re-fit ends. The losses are :func:`criterion_losses` with ``knee``."""
    l2 = policy_l2(policy)
    budget = options.refit_max_iter
    pause = budget
    if (options.race_bound is not None and budget > RACE_ITER
            and len(masks) * _held_bytes(policy, demos) <= RACE_MEMORY):
        pause = RACE_ITER

    def validation_losses(fit: StagedRefit) -> tuple[np.ndarray, object]:
        model = fit.model()
        return criterion_losses(demonstration_losses(model, validation.states,
                                                     validation.actions, options.batch_size),
                                knee), model

    def start(mask: np.ndarray) -> tuple[StagedRefit, np.ndarray, object]:
        fit = StagedRefit(policy.module, demos.states[~mask], demos.actions[~mask], l2=l2)
        fit.advance(pause)
        return fit, *validation_losses(fit)

    paused = fit_all(start, masks, options.workers, done=done if pause == budget else None)
    losses = [loss for _, loss, _ in paused]
    models = [model for _, _, model in paused]
    stopped = [False] * len(masks)
    if pause == budget:
        return losses, models, stopped
    clusters = validation_clusters(validation)
    best = losses[min(range(len(masks)), key=lambda i: losses[i].mean())]
    going = []
    for i, (fit, loss, _) in enumerate(paused):
        if i and not fit.finished and behind(loss, best, clusters) > options.race_bound:
            stopped[i], models[i] = True, None
            if done:
                done()
        else:
            going.append(i)

    def finish(i: int) -> tuple[np.ndarray, object]:
        fit = paused[i][0]
        fit.advance(budget - pause)
        return validation_losses(fit)

    for i, (loss, model) in zip(going, fit_all(finish, going, options.workers, done=done),
                                strict=True):
        losses[i], models[i] = loss, model
    return losses, models, stopped


def put_back_rows(
    model, demos: DemoSet, mask: np.ndarray, validation_losses: np.ndarray, quantile: float,
    knee: float | None, batch_size: int = 8192,
) -> np.ndarray:
    """Which of the ``mask`` rows the ``model`` re-fitted without them predicts as well as the
    ``quantile`` of the teacher's held-out rows (``validation_losses``, the criterion's, under
    the same model): a demonstration the policy derived without it gets right, at the teacher's
    own accuracy, did not mislead it. Boolean over ``mask``'s rows, in order."""
    rows = np.flatnonzero(mask)
    losses = criterion_losses(demonstration_losses(model, demos.states[rows],
                                                   demos.actions[rows], batch_size), knee)
    return losses <= np.quantile(validation_losses, quantile)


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


def placebo_masks(
    sizes: list[int], settled: np.ndarray, units: np.ndarray | None, count: int, seed: int,
    pool: np.ndarray | None = None,
) -> list[np.ndarray]:
    """``count`` removals of random rows beyond the ``settled`` ones (which each removes too), of
    sizes spread evenly over the proposals' ``sizes`` (rows removed beyond the settled), by
    whole ``units`` (moments or groups; rows when None), drawn from the ``pool`` rows (all when
    None; at least one unit of it left): seeded by ``seed``. None for no sizes."""
    eligible = ~settled if pool is None else ~settled & pool
    free = np.flatnonzero(eligible)
    if not sizes or count < 1 or len(free) < 2:
        return []
    ordered = np.sort(sizes)
    picked = ordered[np.round(np.linspace(0, len(ordered) - 1, count)).astype(int)]
    codes = free if units is None else np.asarray(units)[free]
    kinds, index, counts = np.unique(codes, return_inverse=True, return_counts=True)
    rng = np.random.default_rng(np.random.SeedSequence([seed, PLACEBOS]))
    masks = []
    for size in picked:
        order = rng.permutation(len(kinds))
        taken = np.cumsum(counts[order])
        last = min(int(np.searchsorted(taken, min(size, len(free) - 1))), len(kinds) - 2)
        mask = settled.copy()
        mask[free[np.isin(index, order[: last + 1])]] = True
        masks.append(mask)
    return masks


def lottery_variance(baseline: np.ndarray, placebos: list[np.ndarray],
                     clusters: np.ndarray | None) -> float:
    """The variance a re-fit's validation loss has beyond the validation rows' sampling error:
    the spread of the ``placebos``' mean gains over removing nothing (``baseline``'s losses),
    less the mean of their squared standard errors (paired, clustered), at least 0; 0 with
    fewer than 2 placebos. Which rows go and where the optimiser stops move a re-fit's loss by
    chance; a removal's gain has to stand out against that too."""
    if len(placebos) < 2:
        return 0.0
    gains = np.array([(baseline - losses).mean() for losses in placebos])
    sampling = np.mean([standard_error(baseline - losses, clusters) ** 2 for losses in placebos])
    return max(0.0, float(gains.var(ddof=1) - sampling))


def comparison_error(difference: np.ndarray, clusters: np.ndarray | None,
                     lottery: float = 0.0) -> float:
    """The standard error of the mean of ``difference`` between two re-fits' validation losses:
    the validation rows' sampling error (:func:`standard_error`) and each re-fit's own
    ``lottery`` variance (:func:`lottery_variance`)."""
    return float(np.sqrt(standard_error(difference, clusters) ** 2 + 2.0 * lottery))


def choose(
    losses: dict[tuple, np.ndarray],
    removed: dict[tuple, int],
    clusters: np.ndarray | None = None,
    lottery: float = 0.0,
) -> tuple:
    """The proposal removing the fewest rows among those within one standard error of the best
    mean validation loss (paired differences, clustered by ``clusters``, with the re-fits'
    ``lottery`` variance: :func:`comparison_error`)."""
    best = min(losses, key=lambda key: losses[key].mean())
    within = []
    for key, values in losses.items():
        difference = values - losses[best]
        if difference.mean() <= comparison_error(difference, clusters, lottery):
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
    baseline: tuple = (),
    baseline_losses: np.ndarray | None = None,
    lottery: float = 0.0,
    lottery_bound: float | None = None,
) -> tuple:
    """:func:`choose` among the removals whose gain over removing nothing (the key
    ``baseline``: ``()``, or the rows every proposal removes) exceeds ``bound`` standard errors
    (default :func:`significance_bound` at ``level``; with the re-fits' ``lottery`` variance,
    :func:`comparison_error`), or with a ``lottery_bound`` the stricter of ``bound`` errors
    without the lottery and ``lottery_bound`` errors with it; removing nothing when none does.
    The ``baseline_losses`` are the baseline's when it is not among ``losses`` (its re-fit
    stopped early)."""
    none = losses[baseline] if baseline_losses is None else baseline_losses
    bound = significance_bound(len(losses) - 1, level) if bound is None else bound
    earned = {}
    for key, values in losses.items():
        gain = none - values
        if lottery_bound is None:
            needed = bound * comparison_error(gain, clusters, lottery)
        else:
            needed = max(bound * comparison_error(gain, clusters),
                         lottery_bound * comparison_error(gain, clusters, lottery))
        if key == baseline or gain.mean() > needed:
            earned[key] = values
    return choose(earned, removed, clusters, lottery) if earned else baseline


def _rough_kept(rough: np.ndarray | None, removed: np.ndarray, episodes) -> dict:
    """How many ``rough`` rows (and their episodes) the chosen removal keeps: what a teacher
    should hear of careless operators whose removal did not earn its place."""
    if rough is None:
        return {}
    kept = rough & ~removed
    return {"rough_kept_rows": int(kept.sum()),
            "rough_kept_episodes": int(len(np.unique(np.asarray(episodes)[kept])))}


@dataclass
class Round:
    """One choice of ``auto`` on the ``rows`` [n] of the training set it was made on: the
    candidates' ``scores`` there, every proposal (detector and alpha pairs, ``masks`` over the
    rows, validation ``losses``), the ``chosen`` key with its re-fitted ``model``, its
    detector ``name`` and ``alpha``, the ``settled`` rows every proposal removed and the
    ``rough`` ones, what a later round reuses: the ``tolerance_scale`` and the kinematic
    ``misfit_squared`` with its ``kinematic_scale`` and ``sides``' z and tolerance, the
    proposals whose re-fits ``stopped``
    early (:func:`refit_proposals`; their losses are those at the pause), ``temporal``'s
    ``lag_shift``, the proposal first chosen with the one ``put_back`` made of it (None
    when no row went back), and the re-fits' ``lottery`` variance (:func:`lottery_variance`)
    with the first round's placebos' mean ``placebo_gains`` over removing nothing and their
    ``placebo_sizes`` (rows beyond the settled) behind it."""

    rows: np.ndarray
    scores: dict
    proposals: dict
    masks: dict
    losses: dict
    model: object
    chosen: tuple
    name: str
    alpha: float
    settled: np.ndarray | None
    rough: np.ndarray | None
    tolerance_scale: float
    misfit_squared: np.ndarray | None
    stopped: set = frozenset()
    lag_shift: float = 0.0
    kinematic_scale: float = 1.0
    sides: tuple[np.ndarray, float] | None = None
    put_back: tuple[tuple, tuple] | None = None
    lottery: float = 0.0
    placebo_gains: tuple[float, ...] = ()
    placebo_sizes: tuple[int, ...] = ()
    acquitted: np.ndarray | None = None

    @property
    def n_acquitted(self) -> int:
        """Rows the loss candidates acquitted (:func:`kinematic_acquittals`)."""
        return 0 if self.acquitted is None else int(self.acquitted.sum())

    @property
    def n_put_back(self) -> int:
        """How many rows of the proposal first chosen went back (0 when the choice is another)."""
        if self.put_back is None or self.chosen != self.put_back[1]:
            return 0
        first, then = self.put_back
        return int(self.masks[first].sum() - self.masks[then].sum())

    def reused(self, kept: np.ndarray) -> dict:
        """What the next round, on the ``kept`` rows, takes over from this one."""
        at = np.searchsorted(self.rows, kept)
        squared = None if self.misfit_squared is None else self.misfit_squared[at]
        sides = None if self.sides is None else (self.sides[0][at], self.sides[1])
        return {"tolerance_scale": self.tolerance_scale, "misfit_squared": squared,
                "kinematic_scale": self.kinematic_scale, "sides": sides}

    @property
    def removed(self) -> np.ndarray:
        """The rows (of the whole training set) the chosen proposal removes."""
        return self.rows[self.masks[self.chosen]]

    @property
    def n_removed(self) -> int:
        """How many rows the chosen proposal removes."""
        return int(self.masks[self.chosen].sum())

    def table(self) -> list[dict]:
        """Every proposal's detector, alpha, rows removed, mean validation loss and whether its
        re-fit stopped early."""
        return [
            {"detector": detector, "alpha": a, "n_removed": int(self.masks[key].sum()),
             "validation_loss": float(self.losses[key].mean()),
             "stopped_early": key in self.stopped,
             "put_back": self.put_back is not None and key == self.put_back[1]}
            for key in self.masks
            for detector, a in self.proposals[key]
        ]

    def summary(self) -> dict:
        """What a teacher reads of the round: the choice, its size, the validation losses of
        removing nothing more and of the choice, the re-fits."""
        return {
            "chosen": self.name, "alpha": self.alpha, "n_rows": len(self.rows),
            "n_removed": self.n_removed, "n_put_back": self.n_put_back,
            "refits": len(self.masks),
            "refits_stopped_early": len(self.stopped),
            "validation_loss_none": float(self.losses[next(iter(self.masks))].mean()),
            "validation_loss_chosen": float(self.losses[self.chosen].mean()),
            "candidates": self.table(),
        }


def placebo_lottery(
    policy: TrainedPolicy, demos: DemoSet, masks: dict[tuple, np.ndarray],
    baseline: np.ndarray, labels: np.ndarray | None, validation: DemoSet,
    options: AutoOptions, seed: int, quiet: bool, knee: float | None,
) -> tuple[float, tuple[float, ...], tuple[int, ...]]:
    """The re-fits' lottery variance (:func:`lottery_variance`; 0 without placebos) from
    ``options.placebos`` re-fits without random rows (:func:`placebo_masks`: whole groups by
    ``labels``, else moments, drawn from the rows no proposal of ``masks`` removes, the first
    of which is the baseline, whose re-fit's validation losses are ``baseline``), with the
    placebos' mean gains over the baseline and their sizes beyond it."""
    if not options.placebos or len(masks) < 2:
        return 0.0, (), ()
    nothing, *proposed = masks.values()
    # Drawn from the rows no proposal removes: what the candidates take for correct, so that the
    # placebos' spread is that of removing correct rows, not of how many errors they hit.
    pool = ~np.logical_or.reduce(proposed)
    placebos = placebo_masks([int((m & ~nothing).sum()) for m in proposed], nothing,
                             labels if labels is not None else moments(demos),
                             options.placebos, seed, pool)
    if not placebos:
        return 0.0, (), ()
    with progress_bar("re-fits without random rows (placebos)", len(placebos), quiet) as bar:
        placebo_losses, _, _ = refit_proposals(policy, demos, placebos, validation,
                                               replace(options, race_bound=None),
                                               done=bar.advance, knee=knee)
    gains = tuple(float((baseline - p).mean()) for p in placebo_losses)
    sizes = tuple(int((m & ~nothing).sum()) for m in placebos)
    return (lottery_variance(baseline, placebo_losses, validation_clusters(validation)),
            gains, sizes)


def choice_round(
    policy: TrainedPolicy,
    train: DemoSet,
    rows: np.ndarray,
    anchor: DemoSet,
    validation: DemoSet,
    options: AutoOptions,
    seed: int,
    quiet: bool,
    reused: dict | None = None,
    label: str = "choosing the detector (re-fits)",
    knee: float | None = None,
    lottery: float | None = None,
) -> Round:
    """One choice (module docstring, steps 2-4) on the training ``rows`` (sorted) of ``train``,
    the policy ``policy`` derived on them; with what an earlier round found ``reused``
    (:meth:`Round.reused`) a later round, chosen by :func:`choose_gated`; the re-fits judged
    by :func:`criterion_losses` with ``knee`` (the first round's :func:`criterion_knee`). Every
    comparison counts the re-fits' ``lottery`` variance (a later round's: the first round's),
    or, when None, the :func:`lottery_variance` of ``options.placebos`` re-fits without random
    rows (:func:`placebo_masks`)."""
    demos = train.subset(rows)
    scores = candidate_scores(policy, demos, anchor, options, seed, quiet,
                              validation if options.outlier_rule == "teacher" else None,
                              **(reused or {}))
    labels = demos.labels(options.group_by) if options.group_by else None
    scale, rough, squared = scores.tolerance_scale, scores.rough, scores.misfit_squared
    acquitted = scores.acquitted
    lag_shift, kinematic_scale, sides = scores.lag_shift, scores.kinematic_scale, scores.sides
    settled = scores.contradicted if labels is None else None
    if settled is not None:  # the views prove these wrong: every proposal removes them
        scores = {name: contradicted_first(values, settled, scores.agreement)
                  for name, values in scores.items()}
    proposals, masks = propose(scores, options.alphas, labels, len(demos), settled)
    with progress_bar(label, len(masks), quiet) as bar:
        each, models, early = refit_proposals(policy, demos, list(masks.values()), validation,
                                              options, done=bar.advance, knee=knee)
    losses = dict(zip(masks, each, strict=True))
    stopped = {key for key, early in zip(masks, early, strict=True) if early}
    finished = {key: loss for key, loss in losses.items() if key not in stopped}
    removed = {key: int(mask.sum()) for key, mask in masks.items()}
    clusters = validation_clusters(validation)

    baseline = next(iter(masks))  # removing nothing, or only what the views contradict
    gains, sizes = (), ()
    if lottery is None:
        lottery, gains, sizes = placebo_lottery(policy, demos, masks, losses[baseline], labels,
                                                validation, options, seed, quiet, knee)

    def pick() -> tuple:
        if reused is None and options.gain_bound is None:
            return choose(finished, removed, clusters, lottery)
        # a later round's bound counts every proposal looked at, stopped early or not
        bound = options.gain_bound if reused is None else significance_bound(len(masks) - 1)
        return choose_gated(finished, removed, clusters, bound=bound, baseline=baseline,
                            baseline_losses=losses[baseline], lottery=lottery,
                            lottery_bound=None if reused is None else options.gain_bound)

    chosen = pick()
    models = dict(zip(masks, models, strict=True))
    put_back = None
    if options.put_back and labels is None and chosen != next(iter(masks)):
        back = put_back_rows(models[chosen], demos, masks[chosen], losses[chosen],
                             options.put_back, knee, options.batch_size)
        mask = masks[chosen].copy()
        mask[np.flatnonzero(mask)[back]] = False
        if settled is not None:
            mask |= settled  # what the views contradict never goes back
        key = tuple(np.flatnonzero(mask))
        if key not in masks:
            with progress_bar("putting back (re-fit)", 1, quiet) as bar:
                (loss,), (refitted,), _ = refit_proposals(
                    policy, demos, [mask], validation, replace(options, race_bound=None),
                    done=bar.advance, knee=knee)
            proposals[key], masks[key], models[key] = list(proposals[chosen]), mask, refitted
            losses[key] = finished[key] = loss
            removed[key] = int(mask.sum())
            put_back = (chosen, key)
            chosen = pick()
    name, alpha = proposals[chosen][0]
    return Round(rows, dict(scores), proposals, masks, losses, models[chosen], chosen, name,
                 alpha, settled, rough, scale, squared, stopped, lag_shift, kinematic_scale, sides,
                 put_back, lottery, gains, sizes, acquitted)


def removed_first(values: np.ndarray, earlier: list[np.ndarray], n: int,
                  rows: np.ndarray) -> np.ndarray:
    """Scores [n] for the whole training set: ``values`` on the ``rows`` the last round judged,
    and below all of them the rows ``earlier`` rounds removed, round by round in the order
    given, so that Algorithm 1 removes those first (:func:`contradicted_first`) and of the rest
    what the last round's alpha removes on its rows alone."""
    full = np.zeros(n)
    full[rows] = values
    order = np.concatenate(earlier)
    settled = np.zeros(n, dtype=bool)
    settled[order] = True
    rank = np.zeros(n)
    rank[order] = -np.arange(len(order), 0, -1, dtype=float)
    return contradicted_first(full, settled, rank)


def _removal_order(done: Round) -> np.ndarray:
    """The rows a round removed, most negative first by its chosen detector's scores."""
    mask = done.masks[done.chosen]
    local = np.flatnonzero(mask)
    values = done.scores[done.name][local]
    return done.rows[local[np.argsort(values, kind="stable")]]


#: Why a row the views contradict is removed.
CONTRADICTED_REASON = "the other camera views of its moment record another action"


def removal_reasons(rounds: list[Round], n: int) -> np.ndarray:
    """Per row of the training set [n]: the round, detector and alpha whose choice removed it,
    :data:`CONTRADICTED_REASON` for a row its moment's views contradict, ``""`` if kept."""
    reasons = np.full(n, "", dtype=object)
    for number, done in enumerate(rounds, start=1):
        if done.name != "none":
            reasons[done.removed] = f"round {number}: {done.name} at alpha {done.alpha:g}"
        if done.settled is not None:
            reasons[done.rows[done.settled]] = CONTRADICTED_REASON
    return reasons


def auto(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: AutoOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """The chosen candidate's scores, with every removed row's reason
    (:func:`removal_reasons`); ``diagnostics["chosen"]`` names it (``"none"`` when removing
    nothing is chosen, and the rows are then ranked by :data:`RANKING_WHEN_NONE`, named by
    ``diagnostics["scored_by"]``), ``diagnostics["alpha"]`` is the chosen alpha and
    ``diagnostics["candidates"]`` every proposal's validation loss (module docstring). While a
    round removes something, and up to ``options.rounds`` rounds, the choice is made again on
    the rows it keeps, with the policy re-fitted without the removed ones
    (``diagnostics["choice_rounds"]``); the scores then put every row an earlier round removed below
    the last removing round's scores of the rest. With fewer than 2 x :data:`MIN_VALIDATION`
    reference demonstrations there is nothing to choose on: ``cv-residual`` at the paper's
    alpha, with a warning."""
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
    knee = criterion_knee(policy, validation, options)  # one criterion for every round
    rounds = [choice_round(policy, train, np.arange(len(train)), anchor, validation, options,
                           seed, quiet, knee=knee)]
    while rounds[-1].name != "none" and len(rounds) < options.rounds:
        last = rounds[-1]
        kept = np.setdiff1d(last.rows, last.removed)
        refitted = replace(policy, module=last.model)
        rounds.append(choice_round(
            refitted, train, kept, anchor, validation, options, seed, quiet,
            last.reused(kept), f"round {len(rounds) + 1}: choosing again (re-fits)", knee,
            rounds[0].lottery,
        ))
    removing = [r for r in rounds if r.name != "none"]
    final = removing[-1] if removing else rounds[0]
    name, alpha = final.name, final.alpha
    # Nothing earning its removal says nothing about which ranking is right: the rows are then
    # ranked by the held-out residual, the detector used when there is nothing to choose on.
    scored_by = name if name != "none" else (
        RANKING_WHEN_NONE if RANKING_WHEN_NONE in final.scores else next(iter(final.scores))
    )
    score = final.scores[scored_by]
    if final.n_put_back:
        # Algorithm 1 cannot leave out the rows put back: every round's rows are put first, and
        # alpha is where it stops right after them.
        order = [_removal_order(r) for r in removing]
        score = removed_first(score, order, len(train), final.rows)
        settled = np.zeros(len(train), dtype=bool)
        settled[np.concatenate(order)] = True
        alpha = alpha_removing_only(score, settled)
    elif final is not rounds[0]:
        earlier = [_removal_order(r) for r in removing[:-1]]
        score = removed_first(score, earlier, len(train), final.rows)
    elif name == "none" and final.settled is not None:
        alpha = alpha_removing_only(score, final.settled)
    judged = rounds[-1]
    diagnostics = {
        "chosen": name,
        "scored_by": scored_by,
        "alpha": alpha,
        "n_removed_chosen": sum(r.n_removed for r in removing or rounds[:1]),
        "candidates": rounds[0].table(),
        "choice_rounds": [r.summary() for r in rounds],
        "n_anchor": len(anchor),
        "n_validation": len(validation),
        "criterion": options.criterion,
        "criterion_knee": knee,
        "gain_bound": options.gain_bound,
        "lottery_sd": float(np.sqrt(rounds[0].lottery)),
        "placebo_gains": list(rounds[0].placebo_gains),
        "placebo_sizes": list(rounds[0].placebo_sizes),
        "view_losses": options.view_losses if moments(train) is not None else None,
        "view_misfits": options.view_misfits if moments(train) is not None else None,
        "n_acquitted": rounds[0].n_acquitted,
        "refits": sum(len(r.masks) for r in rounds),
        "placebo_refits": len(rounds[0].placebo_sizes),
        "refits_stopped_early": sum(len(r.stopped) for r in rounds),
        "n_put_back": sum(r.n_put_back for r in rounds),
        "put_back": options.put_back,
        "race_iter": RACE_ITER,
        "race_bound": options.race_bound,
        "tolerance_scale": rounds[0].tolerance_scale,
        "kinematic_scale": rounds[0].kinematic_scale,
        "lag_shift": rounds[0].lag_shift,
        "n_contradicted": sum(0 if r.settled is None else int(r.settled.sum()) for r in rounds),
        **_rough_kept(judged.rough, judged.masks[judged.chosen],
                      None if train.episodes is None else train.episodes[judged.rows]),
        "n_negative": int((score < 0).sum()),
        "seconds": {"total": time.perf_counter() - start},
    }
    return Scores(score, diagnostics, removal_reasons(rounds, len(train)))
