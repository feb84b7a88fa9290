"""The detection study: which detector finds the misleading demonstrations, in which regime.

For every regime and misleading share: derive the policy on the corrupted training set, score every
demonstration with each detector, measure how well the scores rank the misleading ones (AUROC and
average precision, low score = suspect), handle the scores with Algorithm 1 at alpha, derive the
policy again on what is kept and measure its test PCR, beside the oracle (every misleading
demonstration removed by hand).

:func:`influence_explanation` measures why the paper's detector fails in the ``sessions`` regime:
first-order influence against actual leave-one-out retraining on a sample, and the effect on the
reference loss of removing all misleading demonstrations at once against the sum of their
individual influences.
"""

from __future__ import annotations

import copy
import time

import numpy as np
import pandas as pd
from scipy.stats import pearsonr, spearmanr
from torch import nn

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.registry import DETECTORS, detect
from demoscrub.detectors.residual import demonstration_losses
from demoscrub.experiments.generator import NaoBenchmark, generate_benchmark
from demoscrub.handling import algorithm1
from demoscrub.metrics import detection_quality, pcr
from demoscrub.pipeline import compute_influence, fit_policy
from demoscrub.policies.derivation import derive_policy
from demoscrub.policies.io import TrainedPolicy
from demoscrub.progress import progress_bar

ALPHA = 0.10
#: Every detector but the pooled ones alone (they judge whole episodes; cv-combined holds them),
#: ``temporal``, ``jitter`` and ``sides`` (they look for lags, careless operators and confused
#: sides only: the error-kind study judges them) and ``loo`` (a re-fit per episode;
#: docs/policies.md measures it); nor ``views`` and ``cv-moment``, which need several camera
#: views of a moment (the benchmark's ``--views``).
STUDY_DETECTORS = tuple(
    name for name in DETECTORS
    if name not in ("cv-episode", "temporal", "jitter", "sides", "loo", "views", "cv-moment")
)
#: Gradient tolerance of the leave-one-out retrainings: one demonstration of thousands changes
#: the reference loss by 1e-6 to 1e-4, so the minimum must be found far more precisely.
LOO_GRAD_TOL = 1e-10


def training_set(bench: NaoBenchmark, share: float) -> tuple[DemoSet, np.ndarray]:
    """The training set with ``share`` misleading demonstrations (0: the clean set) and its
    misleading mask."""
    if share == 0:
        return bench.clean, np.zeros(len(bench.clean), dtype=bool)
    if share not in bench.corrupted:
        raise ValueError(f"no training set with {share} misleading; expected 0 or one of "
                         f"{sorted(bench.corrupted)}")
    return bench.corrupted[share], bench.labels[share]["misleading"].to_numpy() == 1


def pcr_on(policy: TrainedPolicy, demos: DemoSet) -> float:
    """PCR (%) of the policy, limiting filter applied, on a set (the test set)."""
    return pcr(policy.predict(demos.states), demos.actions)


def reference_loss(module: nn.Module, reference: DemoSet) -> float:
    """L_ref (eq. 3) of a policy module."""
    return float(demonstration_losses(module, reference.states, reference.actions).mean())


def share_rows(
    bench: NaoBenchmark,
    share: float,
    detectors: tuple[str, ...],
    *,
    policy: str,
    seed: int,
    alpha: float,
    bar,
) -> list[dict]:
    """The study's rows for one training set: one per detector."""
    train, misleading = training_set(bench, share)
    test = bench.test
    start = time.perf_counter()
    base, _ = fit_policy(train, policy, seed=seed)
    derive_seconds = time.perf_counter() - start
    bar.advance()
    # Without misleading demonstrations the oracle removes nothing: it is the base policy.
    oracle = base
    if misleading.any():
        oracle, _ = fit_policy(train.subset(~misleading), policy, seed=seed)
    bar.advance()
    common = {
        "regime": bench.regime,
        "share": share,
        "n_misleading": int(misleading.sum()),
        "pcr_before": pcr_on(base, test),
        "pcr_oracle": pcr_on(oracle, test),
    }
    rows = []
    for name in detectors:
        start = time.perf_counter()
        result = detect(name, base, train, bench.reference, seed=seed, quiet=True)
        seconds = time.perf_counter() - start
        # The auto detector chose its alpha on the held-out reference set.
        handling = algorithm1(result.score, result.diagnostics.get("alpha", alpha))
        after = base
        if len(handling.removed):
            after, _ = fit_policy(train.subset(handling.kept), policy, seed=seed)
        quality = detection_quality(-result.score, misleading)
        rows.append({
            "detector": name,
            **common,
            "auroc": quality.auroc,
            "average_precision": quality.average_precision,
            "r": handling.r_before,
            "n_removed": len(handling.removed),
            "misleading_removed": int(misleading[handling.removed].sum()),
            "pcr_after": pcr_on(after, test),
            "seconds": seconds,
            "derive_seconds": derive_seconds,
        })
        bar.advance()
    return rows


def detector_table(
    regimes: tuple[str, ...] = ("iid", "sessions"),
    shares: tuple[float, ...] = (0.08, 0.32),
    detectors: tuple[str, ...] = STUDY_DETECTORS,
    *,
    small: bool = False,
    seed: int = 0,
    policy: str = "nao-imitation",
    alpha: float = ALPHA,
    quiet: bool = True,
) -> pd.DataFrame:
    """Detectors x regimes x misleading shares on the generated benchmark.

    ``shares`` may hold 0 (the clean training set) and any of the generator's shares; all six are
    ``(0, 0.02, 0.04, 0.08, 0.16, 0.32)``.

    Columns: detector, regime, share, auroc, average_precision (NaN without misleading
    demonstrations), r (eq. 12 on the detector's scores), n_removed and misleading_removed (by
    Algorithm 1 at ``alpha``), n_misleading, pcr_before (test PCR of the policy derived on the
    training set), pcr_after (derived on what Algorithm 1 keeps), pcr_oracle (derived without the
    misleading demonstrations), seconds (the detector's own time) and derive_seconds (the base
    derivation's, which every detector needs first).
    """
    unknown = [name for name in detectors if name not in DETECTORS]
    if unknown:
        raise ValueError(f"unknown detectors {unknown}; expected some of {list(DETECTORS)}")
    rows = []
    total = len(regimes) * len(shares) * (len(detectors) + 2)
    with progress_bar("detection study", total=total, quiet=quiet) as bar:
        for regime in regimes:
            bench = generate_benchmark(regime, small=small, seed=seed)
            for share in shares:
                bar.update(info=f"{regime} {share:.0%}")
                rows += share_rows(
                    bench, share, detectors, policy=policy, seed=seed, alpha=alpha, bar=bar
                )
    columns = [
        "detector", "regime", "share", "auroc", "average_precision", "r", "n_removed",
        "misleading_removed", "n_misleading", "pcr_before", "pcr_after", "pcr_oracle", "seconds",
        "derive_seconds",
    ]
    return pd.DataFrame(rows)[columns]


#: The small generated sets of the memorisation study: (training size, misleading share, seed).
SYNTHETIC_CASES = ((200, 0.1, 2), (300, 0.1, 0), (300, 0.3, 0), (1000, 0.1, 1))


def synthetic_table(
    cases: tuple[tuple[int, float, int], ...] = SYNTHETIC_CASES,
    detectors: tuple[str, ...] = STUDY_DETECTORS,
    *,
    policy: str = "mlp",
) -> pd.DataFrame:
    """AUROC and average precision of each detector on small generated sets
    (:func:`demoscrub.experiments.synthetic.synthetic_sets`, reference set a third of the training
    set), where a network has parameters to spare and can fit its misleading demonstrations."""
    from demoscrub.experiments.synthetic import synthetic_sets

    rows = []
    for n, share, seed in cases:
        train, reference, bad = synthetic_sets(
            n_train=n, n_ref=max(n // 3, 20), bad_frac=share, seed=seed
        )
        misleading = np.isin(np.arange(n), bad)
        base, _ = fit_policy(train, policy, seed=seed)
        for name in detectors:
            scores = detect(name, base, train, reference, seed=seed, quiet=True).score
            worst = np.argsort(scores, kind="stable")[: len(bad)]
            quality = detection_quality(-scores, misleading)
            rows.append({
                "detector": name, "n_train": n, "share": share,
                "auroc": quality.auroc, "average_precision": quality.average_precision,
                "precision_at_n_misleading": float(misleading[worst].mean()),
            })
    return pd.DataFrame(rows)


def retrained_reference_loss(
    policy: TrainedPolicy, train: DemoSet, reference: DemoSet, kept: np.ndarray, max_iter: int
) -> float:
    """L_ref after retraining a copy of the policy on ``train[kept]`` from theta_hat (the
    normalisation kept, as the influence's leave-one-out assumes)."""
    module = copy.deepcopy(policy.module)
    derive_policy(
        module,
        train.states[kept],
        train.actions[kept],
        l2=policy.info["derivation"]["l2"],
        max_iter=max_iter,
        grad_tol=LOO_GRAD_TOL,
        fit_normalisation=False,
    )
    return reference_loss(module, reference)


def leave_one_out_sample(misleading: np.ndarray, size: int, seed: int) -> np.ndarray:
    """Half misleading, half normal demonstrations, drawn at random (seeded)."""
    rng = np.random.default_rng(seed)
    bad, good = np.flatnonzero(misleading), np.flatnonzero(~misleading)
    n_bad = min(size // 2, len(bad))
    return np.r_[
        rng.choice(bad, n_bad, replace=False), rng.choice(good, size - n_bad, replace=False)
    ]


def influence_explanation(
    regime: str,
    share: float = 0.08,
    *,
    sample_size: int = 16,
    small: bool = False,
    seed: int = 0,
    policy: str = "nao-imitation",
    max_iter: int = 500,
    quiet: bool = True,
) -> dict:
    """Why the paper's influence does or does not find the misleading demonstrations.

    Returns a dict with ``loo`` (a DataFrame: row, misleading, influence, actual leave-one-out
    change of L_ref), its Pearson and Spearman correlations and sign agreement, the AUROC of the
    influence and of the actual change within the sample (would exact retraining find the
    misleading ones?), the mean actual change for misleading and normal rows, and the group
    effect: ``group_actual`` (L_ref after retraining without every misleading demonstration,
    minus L_ref retrained on the full set) and ``group_first_order`` (the sum of their
    influences). Every retraining starts at theta_hat and
    is compared with a control retrained on the full set, so that further training alone cancels.
    """
    bench = generate_benchmark(regime, small=small, seed=seed)
    train, misleading = training_set(bench, share)
    reference = bench.reference
    if not misleading.any():
        raise ValueError("the explanation needs misleading demonstrations; share must be > 0")
    base, _ = fit_policy(train, policy, seed=seed)
    influence = compute_influence(base, train, reference).influence
    sample = leave_one_out_sample(misleading, sample_size, seed)
    everything = np.ones(len(train), dtype=bool)
    with progress_bar("leave-one-out retraining", total=len(sample) + 2, quiet=quiet) as bar:
        control = retrained_reference_loss(base, train, reference, everything, max_iter)
        bar.advance()
        actual = []
        for row in sample:
            kept = everything.copy()
            kept[row] = False
            loss = retrained_reference_loss(base, train, reference, kept, max_iter)
            actual.append(loss - control)
            bar.advance()
        group = retrained_reference_loss(base, train, reference, ~misleading, max_iter) - control
        bar.advance()
    actual = np.asarray(actual)
    predicted = influence[sample]
    return {
        "regime": regime,
        "share": share,
        "auroc_paper": detection_quality(-influence, misleading).auroc,
        "loo": pd.DataFrame({
            "row": sample,
            "misleading": misleading[sample].astype(int),
            "influence": predicted,
            "actual": actual,
        }),
        "pearson": float(pearsonr(predicted, actual)[0]),
        "spearman": float(spearmanr(predicted, actual)[0]),
        "sign_agreement": float(np.mean(np.sign(predicted) == np.sign(actual))),
        "auroc_sample_influence": detection_quality(-predicted, misleading[sample]).auroc,
        "auroc_sample_actual": detection_quality(-actual, misleading[sample]).auroc,
        "actual_mean_misleading": float(actual[misleading[sample]].mean()),
        "actual_mean_normal": float(actual[~misleading[sample]].mean()),
        "group_actual": float(group),
        "group_first_order": float(influence[misleading].sum()),
        "reference_loss": reference_loss(base.module, reference),
    }
