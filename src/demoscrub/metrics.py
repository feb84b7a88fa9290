"""Metrics of the paper: PCR, MSE, per-demonstration error, the covariate-shift check, and how
well a score and a removal find the misleading demonstrations."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_PCR_THRESHOLD = 0.5
COVARIATE_SHIFT_AUC = 0.80


def euclidean_errors(predicted: np.ndarray, actual: np.ndarray) -> np.ndarray:
    """Euclidean distance between each predicted and true action vector."""
    return np.linalg.norm(np.asarray(predicted) - np.asarray(actual), axis=1)


def pcr(
    predicted: np.ndarray, actual: np.ndarray, threshold: float = DEFAULT_PCR_THRESHOLD
) -> float:
    """Percentage of demonstrations whose predicted action is within ``threshold`` of the truth."""
    return float(100.0 * np.mean(euclidean_errors(predicted, actual) <= threshold))


def action_mse(predicted: np.ndarray, actual: np.ndarray) -> float:
    """Mean squared error over demonstrations and action dimensions (the paper's MSE)."""
    return float(np.mean((np.asarray(predicted) - np.asarray(actual)) ** 2))


def covariate_shift_auc(train_states: np.ndarray, test_states: np.ndarray, seed: int = 0) -> float:
    """The paper's check: equally many training (label 1) and test (label 0) states, an RBF SVM
    trained on 80 %, AUC-ROC on the other 20 %. Below 0.80 means no covariate shift."""
    # scikit-learn is imported where it is used: it is half a second of every command's start.
    from sklearn.metrics import roc_auc_score
    from sklearn.model_selection import train_test_split
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    rng = np.random.default_rng(seed)
    n = min(len(train_states), len(test_states))
    a = np.asarray(train_states)[rng.choice(len(train_states), n, replace=False)]
    b = np.asarray(test_states)[rng.choice(len(test_states), n, replace=False)]
    x = np.vstack([a, b])
    y = np.concatenate([np.ones(n), np.zeros(n)])
    x_fit, x_eval, y_fit, y_eval = train_test_split(
        x, y, test_size=0.2, random_state=seed, stratify=y
    )
    model = make_pipeline(StandardScaler(), SVC(kernel="rbf", random_state=seed))
    model.fit(x_fit, y_fit)
    return float(roc_auc_score(y_eval, model.decision_function(x_eval)))


@dataclass(frozen=True)
class DetectionQuality:
    """How well a suspicion score and a removal find the misleading demonstrations.

    ``auroc`` and ``average_precision`` rank by the score (None without a score, or when the
    demonstrations are all misleading or all normal); ``precision`` is the misleading share of the
    removed (None when nothing was removed) and ``recall`` the removed share of the misleading.
    Without misleading demonstrations all four are None: there is nothing to find.
    """

    auroc: float | None
    average_precision: float | None
    precision: float | None
    recall: float | None
    n_removed: int
    n_misleading_removed: int


def detection_quality(
    suspicion: np.ndarray | None, misleading: np.ndarray, removed: np.ndarray | None = None
) -> DetectionQuality:
    """Detection quality of ``suspicion`` (higher = more likely misleading: -influence for the
    paper's detector) and of the removal ``removed`` (indices; none when omitted) against the
    ``misleading`` mask."""
    from sklearn.metrics import average_precision_score, roc_auc_score

    misleading = np.asarray(misleading, dtype=bool)
    removed = np.asarray([] if removed is None else removed, dtype=np.int64)
    hit = int(misleading[removed].sum())
    if not misleading.any():
        return DetectionQuality(None, None, None, None, len(removed), hit)
    ranked = suspicion is not None and not misleading.all()
    return DetectionQuality(
        auroc=float(roc_auc_score(misleading, suspicion)) if ranked else None,
        average_precision=float(average_precision_score(misleading, suspicion))
        if ranked else None,
        precision=hit / len(removed) if len(removed) else None,
        recall=hit / int(misleading.sum()),
        n_removed=len(removed),
        n_misleading_removed=hit,
    )


def gap_recovered(
    before: float, after: float, oracle: float, least_gap: float, higher_is_better: bool = True
) -> float | None:
    """Share of the oracle's advantage over ``before`` that ``after`` recovers:
    (after - before) / (oracle - before). None when the oracle is not better than ``before`` by
    at least ``least_gap`` (the errors cost nothing the test set can show, or the oracle is worse):
    there is nothing to recover."""
    gap = oracle - before
    if (gap if higher_is_better else -gap) < least_gap:
        return None
    return float((after - before) / gap)
