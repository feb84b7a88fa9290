"""What the paper's experiments find on one regime, as typed records.

:func:`demoscrub.experiments.paper.run_regime` builds a :class:`RegimeResult`; the report reads
it; :func:`demoscrub.serial.jsonable` writes it into results.json. The records hold numbers,
strings, numpy arrays and each other (and the alpha selection's DataFrame), so that they pickle:
the worker processes of :mod:`demoscrub.experiments.reproduce` return them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from demoscrub.metrics import DetectionQuality
from demoscrub.policies.derivation import DerivationReport


@dataclass(frozen=True)
class Settings:
    """Sizes and training budgets of one run (:mod:`demoscrub.experiments.paper` says why they
    are capped).

    Attributes
    ----------
    small
        The benchmark's small sets (720 / 240 / 240) instead of the paper's sizes.
    base_iter, refit_iter
        L-BFGS iterations of a base policy (from scratch) and of an evaluation-only training
        (warm started).
    fidelity_size, fidelity_iter
        Leave-one-out retrainings of the fidelity check, and their iterations.
    residual_folds, residual_neighbours
        The cross-validated k-NN residual baseline.
    poses, gallery
        Test poses of Fig. 8 and demonstrations in the gallery of the most negative.
    """

    small: bool = False
    base_iter: int = 300
    refit_iter: int = 40
    fidelity_size: int = 8
    fidelity_iter: int = 30
    residual_folds: int = 5
    residual_neighbours: int = 10
    poses: int = 4
    gallery: int = 8


@dataclass(frozen=True)
class Sizes:
    """Demonstrations in each training set, the reference set and the test set."""

    train: int
    reference: int
    test: int


@dataclass(frozen=True)
class Outcome:
    """A policy's test PCR (%) and MSE, and how many demonstrations it was trained without."""

    pcr: float
    mse: float
    n_removed: int


@dataclass(frozen=True)
class ImprovedOutcome(Outcome):
    """The outcome of Algorithm 1 at ``alpha``, and r of what it kept."""

    alpha: float
    r_after: float


@dataclass(frozen=True)
class CovariateShift:
    """Table IV's check of an improved training set against the test set: AUC on the
    shoulder-normalised key joints (``no_shift`` below the paper's 0.80) and on raw pixels."""

    auc: float
    auc_pixels: float
    no_shift: bool


@dataclass(frozen=True)
class SetResult:
    """One training set: its influence, its base policy, and its improvement (Fig. 3-7, Table IV).

    ``r`` is eq. 12; ``influence_balance`` sum I_n / sum |I_n|; ``negative_misleading`` the
    misleading demonstrations of negative influence; ``angle_error_spearman`` Fig. 4's
    correlation. ``before``, ``after`` and ``oracle`` are the base policy, the policy without
    Algorithm 1's removal at the paper's alpha, and the policy without the misleading
    demonstrations. A gap recovered is (after - before) / (oracle - before), None when the oracle
    is too close to before; ``test_errors_lower`` the share of test demonstrations whose error
    dropped.
    """

    share: float
    n_train: int
    n_misleading: int
    r: float
    influence_balance: float
    n_negative: int
    negative_misleading: int
    angle_error_spearman: float | None
    derivation: DerivationReport
    before: Outcome
    after: ImprovedOutcome
    oracle: Outcome
    gap_recovered_pcr: float | None
    gap_recovered_mse: float | None
    detection: DetectionQuality
    test_errors_lower: float
    #: The detector's own scalar diagnostics (solver, damping, ...; they differ by detector).
    influence_diagnostics: dict
    covariate_shift: CovariateShift


@dataclass(frozen=True)
class SweepRow:
    """One alpha of Table III: Algorithm 1's removal and the improved policy's test scores."""

    alpha: float
    r_before: float
    r_after: float
    n_removed: int
    n_misleading_removed: int
    pcr: float
    mse: float


@dataclass(frozen=True)
class Baseline:
    """A comparison strategy on one training set: the test outcome of its removal, and how well
    its ranking score (if any) and its removal find the misleading demonstrations."""

    method: str
    outcome: Outcome
    detection: DetectionQuality


@dataclass(frozen=True)
class AlphaChoice:
    """Alpha chosen without the test set (``table``: per candidate its removal count and
    validation loss), against Table III's best alpha in hindsight."""

    alpha: float
    table: pd.DataFrame
    n_influence_part: int
    n_validation_part: int
    test_pcr_chosen: float
    test_pcr_best: float
    best_alphas: list[float]
    test_pcr_paper_alpha: float
    shortfall: float


@dataclass(frozen=True)
class Retraining:
    """Actual leave-one-out changes of the reference loss under one kind of retraining, and how
    well the predicted influence tracks them."""

    actual: np.ndarray
    pearson: float
    spearman: float
    sign_agreement: float


@dataclass(frozen=True)
class Fidelity:
    """Predicted influence of the sampled ``rows`` against plain and proximal retraining without
    each (``iterations`` L-BFGS iterations from theta_hat; ``damping`` of the influence solve)."""

    rows: np.ndarray
    predicted: np.ndarray
    damping: float
    iterations: int
    plain: Retraining
    proximal: Retraining


@dataclass(frozen=True)
class Imitation:
    """Fig. 8: test poses (rows, ids, key joints), the teacher's angles and each policy's, and
    each policy's Euclidean error."""

    rows: np.ndarray
    ids: np.ndarray | None
    keypoints: np.ndarray
    teacher: np.ndarray
    before: np.ndarray
    after: np.ndarray
    error_before: np.ndarray
    error_after: np.ndarray


@dataclass(frozen=True)
class Gallery:
    """The most negative training demonstrations: key joints, recorded and predicted actions,
    influence, whether misleading, and the angle error."""

    rows: np.ndarray
    ids: np.ndarray | None
    keypoints: np.ndarray
    recorded: np.ndarray
    predicted: np.ndarray
    influence: np.ndarray
    misleading: np.ndarray
    angle_error: np.ndarray


@dataclass(frozen=True)
class StageErrors:
    """Each test demonstration's Euclidean error before, after and for the oracle (Fig. 7)."""

    before: np.ndarray
    after: np.ndarray
    oracle: np.ndarray


@dataclass(frozen=True)
class Arrays:
    """What the figures draw, per training set tag."""

    influence: dict[str, np.ndarray]
    misleading: dict[str, np.ndarray]
    angle_error: dict[str, np.ndarray]
    test_errors: dict[str, StageErrors]


@dataclass(frozen=True)
class RegimeResult:
    """Every experiment of the reproduction on one generated benchmark (one regime).

    ``sets`` and ``baselines`` are keyed by training set tag (``"00"`` the clean set, ``"08"``
    8 % misleading); the ``*_set`` fields name the set an experiment ran on. ``trainings`` counts
    the policies trained; ``seconds`` and ``cpu_seconds`` are per stage.
    """

    regime: str
    seed: int
    policy: str
    detector: str
    settings: Settings
    sizes: Sizes
    sets: dict[str, SetResult]
    table_iii: list[SweepRow]
    table_iii_set: str
    baselines: dict[str, list[Baseline]]
    alpha_selection: AlphaChoice
    fidelity: Fidelity
    fidelity_set: str
    imitation: Imitation
    imitation_set: str
    gallery: Gallery
    gallery_set: str
    arrays: Arrays
    trainings: int
    seconds: dict[str, float]
    cpu_seconds: dict[str, float]
