"""The paper's experiments on the generated Nao benchmark, as pure runners.

Every function takes demonstration sets, policies and influences and returns arrays or the
records of :mod:`demoscrub.experiments.results`; the files, figures and pages are
:mod:`demoscrub.report`'s job.

A regime needs some fifty trainings (six training sets, each before, after and with the misleading
demonstrations removed by hand, the alpha sweep, four baselines, the alpha selection, the
leave-one-out sample). What keeps them to a few minutes on two CPU cores:

- The base policies (one per training set: the policies whose influence is computed and whose
  test scores are "before") are derived (:func:`~demoscrub.policies.fit.fit_policy`) from the
  seeded initial weights by full-batch L-BFGS, capped at :attr:`Settings.base_iter` iterations.
  The derivation's Newton polish is left out: it costs more than the L-BFGS iterations on 7200
  demonstrations and barely lowers the gradient of this network.
- Every other training is evaluation-only: it starts from the base policy of the same training set
  (the corrupted set's theta_hat) and runs :attr:`Settings.refit_iter` L-BFGS iterations on the
  kept demonstrations (:func:`~demoscrub.policies.derivation.derive_policy`, standardisation
  kept; the linear policy is solved in closed form instead). Removing a few percent of the
  demonstrations moves the minimum a short way, and a warm start that has not quite arrived errs
  towards the corrupted policy, so the measured improvement is if anything too small; the oracle
  is trained the same way, so after and oracle compare like with like. (Measured on the iid
  Z_tr,8% and Z_tr,32%: the oracle warm started for 50 iterations reaches a test PCR of 82.8 and
  81.9 %, derived from scratch for 400 iterations 82.9 and 83.0 %.)
- A removal set is trained once (:class:`RefitCache`): the alpha sweep gives the same removal set
  for many alphas, alpha 0 is remove-all-negative, and the alpha selection meets sets the sweep
  already trained.
"""

from __future__ import annotations

import contextlib
import copy
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch
from scipy.stats import pearsonr, spearmanr
from sklearn.model_selection import GroupKFold
from sklearn.neighbors import KNeighborsRegressor

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.registry import DEFAULT_DETECTOR, detect
from demoscrub.experiments.alpha_selection import (
    distinct_removals,
    removal_sets,
    select_alpha,
    split_reference,
)
from demoscrub.experiments.generator import MISLEADING_SHARES, NaoBenchmark, share_tag
from demoscrub.experiments.results import (
    AlphaChoice,
    Arrays,
    Baseline,
    CovariateShift,
    Fidelity,
    Gallery,
    Imitation,
    ImprovedOutcome,
    Outcome,
    RegimeResult,
    Retraining,
    SetResult,
    Settings,
    Sizes,
    StageErrors,
    SweepRow,
)
from demoscrub.handling import Handling, algorithm1, negative_proportion, remove_all_negative
from demoscrub.metrics import (
    COVARIATE_SHIFT_AUC,
    action_mse,
    covariate_shift_auc,
    detection_quality,
    euclidean_errors,
    gap_recovered,
    pcr,
)
from demoscrub.pipeline import compute_influence
from demoscrub.policies.derivation import DerivationReport, derive_policy
from demoscrub.policies.fit import fit_policy, policy_l2
from demoscrub.policies.io import TrainedPolicy
from demoscrub.policies.nao_imitation import NaoImitationPolicy, normalise_keypoints
from demoscrub.progress import Bar

#: The paper's alpha grid (Table III) and the alpha it uses.
ALPHAS: tuple[float, ...] = tuple(round(0.05 * i, 2) for i in range(11))
PAPER_ALPHA = 0.10
#: The Table III set and the set of the imitation pictures (the most misled policy).
SWEEP_SHARE = 0.08
POSES_SHARE = 0.32

Progress = Callable[[str, int], contextlib.AbstractContextManager[Bar]]


@contextlib.contextmanager
def no_progress(description: str, total: int) -> Iterator[Bar]:
    """A progress factory that shows nothing."""
    yield Bar(None, None)


FULL = Settings()
QUICK = Settings(small=True, base_iter=100, refit_iter=25, fidelity_size=5, fidelity_iter=20)


# ---------------------------------------------------------------------------------------------
# Trainings


def refit(
    policy: TrainedPolicy, train: DemoSet, max_iter: int, proximal: float = 0.0
) -> TrainedPolicy:
    """A copy of ``policy`` trained further on ``train`` (warm start; standardisation kept), with
    the proximal term of :func:`~demoscrub.policies.derivation.derive_policy`."""
    module = copy.deepcopy(policy.module)
    report = derive_policy(
        module, train.states, train.actions, l2=policy_l2(policy), max_iter=max_iter,
        fit_normalisation=False, polish=False, proximal=proximal,
    )
    info = {**policy.info, "derivation": report.to_dict(), "n_train": len(train),
            "warm_start": True}
    return TrainedPolicy(module, policy.state_names, policy.action_names,
                         policy.limiting_filter, info)


class RefitCache:
    """Evaluation-only trainings of one training set, one per distinct removal set.

    An empty removal set is the base policy itself: nothing was removed, nothing is retrained.
    """

    def __init__(self, base: TrainedPolicy, train: DemoSet, max_iter: int) -> None:
        self.base, self.train, self.max_iter = base, train, max_iter
        self._policies: dict[bytes, TrainedPolicy] = {}

    @property
    def trainings(self) -> int:
        return len(self._policies)

    def policy(self, removed: np.ndarray) -> TrainedPolicy:
        """The policy trained without the demonstrations at ``removed`` (indices)."""
        removed = np.unique(np.asarray(removed, dtype=np.int64))
        if not len(removed):
            return self.base
        key = removed.tobytes()
        if key not in self._policies:
            kept = np.ones(len(self.train), dtype=bool)
            kept[removed] = False
            self._policies[key] = refit(self.base, self.train.subset(kept), self.max_iter)
        return self._policies[key]


@dataclass(frozen=True)
class Evaluation:
    """The paper's metrics of a policy on the test set: PCR (%), MSE and each test
    demonstration's Euclidean error."""

    pcr: float
    mse: float
    errors: np.ndarray

    def outcome(self, n_removed: int) -> Outcome:
        """The scalars, with how many demonstrations the policy was trained without."""
        return Outcome(self.pcr, self.mse, n_removed)


def evaluate(policy: TrainedPolicy, test: DemoSet) -> Evaluation:
    """The policy's metrics on the test set ``test`` (its limiting filter applied)."""
    predicted = policy.predict(test.states)
    return Evaluation(pcr(predicted, test.actions), action_mse(predicted, test.actions),
                      euclidean_errors(predicted, test.actions))


def mean_loss(policy: TrainedPolicy, demos: DemoSet) -> float:
    """Mean per-demonstration loss of the unfiltered policy (eq. 3 on ``demos``)."""
    return action_mse(policy.predict(demos.states, filtered=False), demos.actions)


# ---------------------------------------------------------------------------------------------
# Experiments on one training set


@dataclass
class TrainingSet:
    """One training set of the benchmark and what is known about its demonstrations."""

    tag: str
    share: float
    demos: DemoSet
    misleading: np.ndarray
    angle_error: np.ndarray


def training_sets(bench: NaoBenchmark) -> dict[str, TrainingSet]:
    """The clean set (tag ``00``) and the corrupted sets, by tag."""
    clean_error = np.linalg.norm(bench.clean.actions - bench.truth, axis=1)
    sets = {"00": TrainingSet("00", 0.0, bench.clean, np.zeros(len(bench.clean), dtype=bool),
                              clean_error)}
    for share in MISLEADING_SHARES:
        labels = bench.labels[share]
        tag = share_tag(share)
        sets[tag] = TrainingSet(tag, share, bench.corrupted[share],
                                labels["misleading"].to_numpy() == 1,
                                labels["angle_error"].to_numpy())
    return sets


def alpha_sweep(
    influence: np.ndarray, cache: RefitCache, test: DemoSet, misleading: np.ndarray,
    alphas: tuple[float, ...] = ALPHAS,
) -> list[SweepRow]:
    """Table III: Algorithm 1 at every alpha, the improved policy's PCR and MSE on the test set."""
    rows = []
    for alpha in alphas:
        handling = algorithm1(influence, alpha)
        evaluation = evaluate(cache.policy(handling.removed), test)
        rows.append(SweepRow(
            alpha=alpha,
            r_before=handling.r_before,
            r_after=handling.r_after,
            n_removed=len(handling.removed),
            n_misleading_removed=int(misleading[handling.removed].sum()),
            pcr=evaluation.pcr,
            mse=evaluation.mse,
        ))
    return rows


def training_losses(policy: TrainedPolicy, train: DemoSet) -> np.ndarray:
    """Each training demonstration's loss at the policy's parameters (unfiltered)."""
    predicted = policy.predict(train.states, filtered=False)
    return np.mean((predicted - train.actions) ** 2, axis=1)


def policy_features(policy: TrainedPolicy, states: np.ndarray) -> np.ndarray:
    """What the policy's core network reads (normalised, standardised key joints)."""
    with torch.no_grad():
        return policy.module.features(torch.as_tensor(states, dtype=torch.float64)).numpy()


def cross_validated_residuals(
    features: np.ndarray, actions: np.ndarray, episodes: np.ndarray, *, folds: int,
    neighbours: int, seed: int,
) -> np.ndarray:
    """Each demonstration's action error under a k-NN regressor fitted on the other folds.

    Folds are whole episodes, so near-duplicate frames of a demonstration's own recording cannot
    vouch for it. The residual detector a practitioner would try first: a large residual says the
    action disagrees with what similar states were shown with.
    """
    residuals = np.empty(len(features))
    splitter = GroupKFold(n_splits=folds, shuffle=True, random_state=seed)
    for fit_rows, held_rows in splitter.split(features, actions, groups=episodes):
        model = KNeighborsRegressor(n_neighbors=neighbours, weights="distance")
        model.fit(features[fit_rows], actions[fit_rows])
        residuals[held_rows] = euclidean_errors(model.predict(features[held_rows]),
                                                actions[held_rows])
    return residuals


def baseline_removals(
    influence: np.ndarray, count: int, losses: np.ndarray, residuals: np.ndarray, seed: int
) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """Removal sets of the comparison strategies: name -> (removed indices, score or None).

    The score (higher = more suspect) is what the strategy ranks by, for its detection quality.
    """
    rng = np.random.default_rng(seed)
    n = len(influence)
    return {
        "random (same count)": (rng.choice(n, size=count, replace=False), None),
        "highest training loss": (np.argsort(-losses, kind="stable")[:count], losses),
        "remove all negative": (remove_all_negative(influence).removed, -influence),
        "cross-validated k-NN residual": (np.argsort(-residuals, kind="stable")[:count],
                                          residuals),
    }


def baselines(
    influence: np.ndarray, removed: np.ndarray, cache: RefitCache, test: DemoSet,
    misleading: np.ndarray, settings: Settings, seed: int,
) -> list[Baseline]:
    """The comparison strategies on one training set, each retrained and scored like Algorithm 1."""
    base, train = cache.base, cache.train
    residuals = cross_validated_residuals(
        policy_features(base, train.states), train.actions, train.labels("episode"),
        folds=settings.residual_folds, neighbours=settings.residual_neighbours, seed=seed,
    )
    strategies = baseline_removals(
        influence, len(removed), training_losses(base, train), residuals, seed
    )
    return [
        Baseline(name, evaluate(cache.policy(rows_removed), test).outcome(len(rows_removed)),
                 detection_quality(score, misleading, rows_removed))
        for name, (rows_removed, score) in strategies.items()
    ]


def covariate_shift(
    train_states: np.ndarray, test_states: np.ndarray, seed: int
) -> CovariateShift:
    """Table IV's check on shoulder-normalised key joints (and on raw pixels, for comparison)."""

    def normalised(states: np.ndarray) -> np.ndarray:
        return normalise_keypoints(torch.as_tensor(states, dtype=torch.float64)).numpy()

    auc = covariate_shift_auc(normalised(train_states), normalised(test_states), seed)
    return CovariateShift(auc, covariate_shift_auc(train_states, test_states, seed),
                          auc < COVARIATE_SHIFT_AUC)


def angle_error_correlation(
    influence: np.ndarray, misleading: np.ndarray, angle_error: np.ndarray
) -> float | None:
    """Fig. 4's Spearman correlation of |I_n| with the angle error, over the misleading
    demonstrations of negative influence (None with fewer than three)."""
    chosen = np.asarray(misleading, dtype=bool) & (np.asarray(influence) < 0)
    if chosen.sum() < 3:
        return None
    return float(spearmanr(-np.asarray(influence)[chosen], np.asarray(angle_error)[chosen])[0])


def fidelity_sample(influence: np.ndarray, size: int, seed: int) -> np.ndarray:
    """Demonstrations to retrain without: the most negative (two fifths), the most positive (one
    fifth) and random others, so the sample spans the range of influences."""
    order = np.argsort(influence, kind="stable")
    n_negative, n_positive = (2 * size) // 5, size // 5
    chosen = list(order[:n_negative]) + list(order[len(order) - n_positive:])
    rest = np.setdiff1d(np.arange(len(influence)), chosen)
    rng = np.random.default_rng(seed)
    chosen += list(rng.choice(rest, size=size - len(chosen), replace=False))
    return np.asarray(chosen, dtype=np.int64)


def influence_fidelity(
    policy: TrainedPolicy, train: DemoSet, reference: DemoSet, influence: np.ndarray,
    damping: float, *, size: int, max_iter: int, seed: int, bar: Bar | None = None,
) -> Fidelity:
    """Predicted I_n against the actual change of the reference loss when z_n is left out.

    Each leave-one-out policy is retrained from theta_hat for ``max_iter`` L-BFGS iterations, and
    so is a control on the full set: actual = L_ref(without z_n) - L_ref(control), which cancels
    what further training alone changes. Two retrainings: plain, and proximal (the solve's damping
    as a pull towards theta_hat), which is what the damped influence approximates; the gap between
    them is the part of retraining a local approximation cannot see.
    """
    sample = fidelity_sample(influence, size, seed)
    actual = {}
    for variant, proximal in (("plain", 0.0), ("proximal", damping)):
        control = mean_loss(refit(policy, train, max_iter, proximal), reference)
        changes = []
        for row in sample:
            kept = np.ones(len(train), dtype=bool)
            kept[row] = False
            changes.append(mean_loss(refit(policy, train.subset(kept), max_iter, proximal),
                                     reference) - control)
            if bar is not None:
                bar.advance()
        actual[variant] = np.asarray(changes)
    predicted = np.asarray(influence)[sample]

    def retraining(values: np.ndarray) -> Retraining:
        return Retraining(values, float(pearsonr(predicted, values)[0]),
                          float(spearmanr(predicted, values)[0]),
                          float(np.mean(np.sign(predicted) == np.sign(values))))

    return Fidelity(sample, predicted, damping, max_iter, retraining(actual["plain"]),
                    retraining(actual["proximal"]))


def imitation_examples(
    test: DemoSet, before: TrainedPolicy, after: TrainedPolicy, count: int, seed: int
) -> Imitation:
    """Fig. 8: test poses drawn at random (seeded), with the angles of both policies and the
    teacher's, and each policy's Euclidean error."""
    rows = np.sort(np.random.default_rng(seed).choice(len(test), size=count, replace=False))
    states = test.states[rows]
    before_angles, after_angles = before.predict(states), after.predict(states)
    return Imitation(
        rows=rows,
        ids=None if test.ids is None else test.ids[rows],
        keypoints=states.reshape(count, -1, 2),
        teacher=test.actions[rows],
        before=before_angles,
        after=after_angles,
        error_before=euclidean_errors(before_angles, test.actions[rows]),
        error_after=euclidean_errors(after_angles, test.actions[rows]),
    )


def negative_gallery(
    policy: TrainedPolicy, train: DemoSet, influence: np.ndarray, misleading: np.ndarray,
    angle_error: np.ndarray, count: int,
) -> Gallery:
    """The most negative training demonstrations, for a teacher to look at: keypoints, the
    recorded action and the action the policy predicts."""
    rows = np.argsort(influence, kind="stable")[:count]
    return Gallery(
        rows=rows,
        ids=None if train.ids is None else train.ids[rows],
        keypoints=train.states[rows].reshape(len(rows), -1, 2),
        recorded=train.actions[rows],
        predicted=policy.predict(train.states[rows]),
        influence=np.asarray(influence)[rows],
        misleading=np.asarray(misleading)[rows],
        angle_error=np.asarray(angle_error)[rows],
    )


# ---------------------------------------------------------------------------------------------
# One regime


class Stopwatch:
    """Wall-clock and CPU seconds per stage (CPU time shows the work when others share the
    cores)."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self._last = (time.perf_counter(), time.process_time())

    def lap(self, stage: str) -> None:
        now = (time.perf_counter(), time.process_time())
        self.wall[stage] = now[0] - self._last[0]
        self.cpu[stage] = now[1] - self._last[1]
        self._last = now


@dataclass(frozen=True)
class Stages:
    """One training set before, after Algorithm 1 at the paper's alpha, and for the oracle."""

    handling: Handling
    oracle_rows: np.ndarray
    before: Evaluation
    after: Evaluation
    oracle: Evaluation


def improvement(
    ts: TrainingSet, base: TrainedPolicy, influence: np.ndarray, cache: RefitCache,
    test: DemoSet,
) -> Stages:
    """Fig. 5-7 on one set: the test evaluations before, after Algorithm 1 at the paper's alpha,
    and of the oracle."""
    handling = algorithm1(influence, PAPER_ALPHA)
    oracle_rows = np.flatnonzero(ts.misleading)
    return Stages(handling, oracle_rows, evaluate(base, test),
                  evaluate(cache.policy(handling.removed), test),
                  evaluate(cache.policy(oracle_rows), test))


def set_result(
    ts: TrainingSet, influence: np.ndarray, derivation: DerivationReport, diagnostics: dict,
    stages: Stages, shift: CovariateShift,
) -> SetResult:
    """What the report says about one training set."""
    handling, before, after, oracle = stages.handling, stages.before, stages.after, stages.oracle
    return SetResult(
        share=ts.share,
        n_train=len(ts.demos),
        n_misleading=int(ts.misleading.sum()),
        r=negative_proportion(influence),
        influence_balance=float(influence.sum() / np.abs(influence).sum()),
        n_negative=int((influence < 0).sum()),
        negative_misleading=int((influence[ts.misleading] < 0).sum()),
        angle_error_spearman=angle_error_correlation(influence, ts.misleading, ts.angle_error),
        derivation=derivation,
        before=before.outcome(0),
        after=ImprovedOutcome(after.pcr, after.mse, len(handling.removed), PAPER_ALPHA,
                              handling.r_after),
        oracle=oracle.outcome(len(stages.oracle_rows)),
        gap_recovered_pcr=gap_recovered(before.pcr, after.pcr, oracle.pcr, 1.0),
        gap_recovered_mse=gap_recovered(
            before.mse, after.mse, oracle.mse, 1e-3, higher_is_better=False
        ),
        detection=detection_quality(-influence, ts.misleading, handling.removed),
        test_errors_lower=float(np.mean(after.errors < before.errors)),
        influence_diagnostics=_plain_diagnostics(diagnostics),
        covariate_shift=shift,
    )


def run_regime(
    bench: NaoBenchmark,
    *,
    policy: str = NaoImitationPolicy.name,
    detector: str = DEFAULT_DETECTOR,
    settings: Settings = FULL,
    seed: int = 0,
    progress: Progress = no_progress,
) -> RegimeResult:
    """Every experiment of the reproduction on one generated benchmark (one regime).

    Per training set the base policy's derivation, r, before/after/oracle scores, detection
    quality and the covariate-shift check; the baselines; Table III; the alpha selection; the
    influence fidelity sample; the arrays the figures draw (influences, labels, per-test errors,
    poses, the gallery); the number of trainings and the seconds per stage.
    """
    regime, test, reference = bench.regime, bench.test, bench.reference
    sets = training_sets(bench)
    watch = Stopwatch()

    bases: dict[str, TrainedPolicy] = {}
    derivations: dict[str, DerivationReport] = {}
    with progress(f"{regime}: deriving policies", len(sets)) as bar:
        for tag, ts in sets.items():
            bases[tag], derivations[tag] = fit_policy(
                ts.demos, policy, seed=seed, max_iter=settings.base_iter, polish=False
            )
            bar.advance()
    watch.lap("deriving policies")

    influences, diagnostics = {}, {}
    with progress(f"{regime}: influence ({detector})", len(sets)) as bar:
        for tag, ts in sets.items():
            result = detect(detector, bases[tag], ts.demos, reference, seed=seed, quiet=True)
            influences[tag], diagnostics[tag] = result.score, result.diagnostics
            bar.advance()
    watch.lap("influence")

    caches = {tag: RefitCache(bases[tag], ts.demos, settings.refit_iter)
              for tag, ts in sets.items()}
    stages: dict[str, Stages] = {}
    with progress(f"{regime}: improving (alpha {PAPER_ALPHA}) and oracles", len(sets)) as bar:
        for tag, ts in sets.items():
            stages[tag] = improvement(ts, bases[tag], influences[tag], caches[tag], test)
            bar.advance()
    removed = {tag: stage.handling.removed for tag, stage in stages.items()}
    watch.lap("improving and oracles")

    sweep = sets[share_tag(SWEEP_SHARE)]
    with progress(f"{regime}: Table III (alpha sweep)", 1) as bar:
        table_iii = alpha_sweep(influences[sweep.tag], caches[sweep.tag], test, sweep.misleading)
        bar.advance()
    watch.lap("alpha sweep")

    comparisons = {}
    with progress(f"{regime}: baselines", len(sets)) as bar:
        for tag, ts in sets.items():
            comparisons[tag] = baselines(influences[tag], removed[tag], caches[tag], test,
                                         ts.misleading, settings, seed)
            bar.advance()
    watch.lap("baselines")

    shifts = {}
    with progress(f"{regime}: covariate shift (Table IV)", len(sets)) as bar:
        for tag, ts in sets.items():
            kept = np.ones(len(ts.demos), dtype=bool)
            kept[removed[tag]] = False
            shifts[tag] = covariate_shift(ts.demos.states[kept], test.states, seed)
            bar.advance()
    watch.lap("covariate shift")

    selection = alpha_selection(bases[sweep.tag], sweep.demos, reference, caches[sweep.tag],
                                table_iii, detector, seed, progress, regime)
    watch.lap("alpha selection")

    with progress(f"{regime}: influence fidelity (leave-one-out)",
                  2 * settings.fidelity_size) as bar:
        if detector == "paper":
            paper_influence, damping = influences[sweep.tag], diagnostics[sweep.tag]["damping"]
        else:
            paper = compute_influence(bases[sweep.tag], sweep.demos, reference)
            paper_influence, damping = paper.influence, paper.diagnostics["damping"]
        fidelity = influence_fidelity(
            bases[sweep.tag], sweep.demos, reference, paper_influence, damping,
            size=settings.fidelity_size, max_iter=settings.fidelity_iter, seed=seed, bar=bar,
        )
    watch.lap("influence fidelity")

    poses = sets[share_tag(POSES_SHARE)]
    imitation = imitation_examples(test, bases[poses.tag],
                                   caches[poses.tag].policy(removed[poses.tag]),
                                   settings.poses, seed)
    gallery = negative_gallery(bases[sweep.tag], sweep.demos, influences[sweep.tag],
                               sweep.misleading, sweep.angle_error, settings.gallery)
    watch.lap("pictures")

    return RegimeResult(
        regime=regime,
        seed=seed,
        policy=policy,
        detector=detector,
        settings=settings,
        sizes=Sizes(train=len(bench.clean), reference=len(reference), test=len(test)),
        sets={tag: set_result(ts, influences[tag], derivations[tag], diagnostics[tag],
                              stages[tag], shifts[tag]) for tag, ts in sets.items()},
        table_iii=table_iii,
        table_iii_set=sweep.tag,
        baselines=comparisons,
        alpha_selection=selection,
        fidelity=fidelity,
        fidelity_set=sweep.tag,
        imitation=imitation,
        imitation_set=poses.tag,
        gallery=gallery,
        gallery_set=sweep.tag,
        arrays=Arrays(
            influence=influences,
            misleading={tag: ts.misleading for tag, ts in sets.items()},
            angle_error={tag: ts.angle_error for tag, ts in sets.items()},
            test_errors={tag: StageErrors(st.before.errors, st.after.errors, st.oracle.errors)
                         for tag, st in stages.items()},
        ),
        trainings=len(sets) + sum(c.trainings for c in caches.values())
        + 2 * (settings.fidelity_size + 1),
        seconds=watch.wall,
        cpu_seconds=watch.cpu,
    )


def alpha_selection(
    base: TrainedPolicy, train: DemoSet, reference: DemoSet, cache: RefitCache,
    table_iii: list[SweepRow], detector: str, seed: int, progress: Progress, regime: str,
) -> AlphaChoice:
    """Choose alpha without the test set, and compare with the best alpha in hindsight.

    The reference set is split by episode into a part that the influence is computed on and a
    part that validates: the chosen alpha is the one whose improved policy has the lowest loss on
    the validation part. That alpha is then applied to the influence on the whole reference set,
    and its test PCR is read from Table III beside the best one there.
    """
    influence_part, validation_part = split_reference(reference, seed=seed)
    influence = detect(detector, base, train, influence_part, seed=seed, quiet=True).score
    total = distinct_removals(removal_sets(influence, ALPHAS))
    with progress(f"{regime}: alpha selection without the test set", total) as bar:

        def validation_loss(removed: np.ndarray) -> float:
            bar.advance()
            return mean_loss(cache.policy(removed), validation_part)

        chosen = select_alpha(influence, ALPHAS, validation_loss)
    test_pcr = {row.alpha: row.pcr for row in table_iii}
    best = max(test_pcr.values())
    chosen_pcr = test_pcr[chosen.alpha]
    return AlphaChoice(
        alpha=chosen.alpha,
        table=chosen.table,
        n_influence_part=len(influence_part),
        n_validation_part=len(validation_part),
        test_pcr_chosen=chosen_pcr,
        test_pcr_best=best,
        best_alphas=[float(a) for a, value in test_pcr.items() if value == best],
        test_pcr_paper_alpha=test_pcr[PAPER_ALPHA],
        shortfall=best - chosen_pcr,
    )


def _plain_diagnostics(diagnostics: dict) -> dict:
    """The JSON-friendly scalars of an influence computation's diagnostics."""
    return {k: v for k, v in diagnostics.items()
            if isinstance(v, str | int | float | bool | dict) or v is None}
