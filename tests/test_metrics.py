"""PCR, MSE, per-demonstration error, the covariate-shift check and detection quality."""

from __future__ import annotations

import numpy as np
import pytest

from demoscrub.metrics import (
    action_mse,
    covariate_shift_auc,
    detection_quality,
    euclidean_errors,
    pcr,
)


def test_pcr_counts_errors_within_the_threshold():
    truth = np.zeros((4, 2))
    predicted = np.array([[0.3, 0.4], [0.0, 0.6], [0.1, 0.0], [3.0, 4.0]])
    np.testing.assert_allclose(euclidean_errors(predicted, truth), [0.5, 0.6, 0.1, 5.0])
    assert pcr(predicted, truth) == 50.0
    assert pcr(predicted, truth, threshold=1.0) == 75.0
    assert action_mse(predicted, truth) == pytest.approx((0.25 + 0.36 + 0.01 + 25.0) / 8)


def test_covariate_shift_check_tells_shifted_from_same_distribution():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(400, 5)), rng.normal(size=(300, 5))
    assert covariate_shift_auc(a, b, seed=0) < 0.65
    assert covariate_shift_auc(a, b + 1.5, seed=0) > 0.8
    assert covariate_shift_auc(a, b, seed=1) == covariate_shift_auc(a, b, seed=1)


def test_detection_quality_of_a_perfect_score_and_a_half_right_removal():
    misleading = np.array([1, 1, 0, 0, 0, 0], dtype=bool)
    quality = detection_quality(np.array([5.0, 4, 1, 0, 0, 0]), misleading, np.array([0, 2]))
    assert quality.auroc == 1.0 and quality.average_precision == 1.0
    assert quality.precision == 0.5 and quality.recall == 0.5
    assert quality.n_removed == 2 and quality.n_misleading_removed == 1


def test_detection_quality_of_a_reversed_score():
    misleading = np.array([1, 0, 0, 1, 0])
    quality = detection_quality(np.array([3.0, -1.0, -2.0, 1.0, -0.5]), misleading)
    reversed_ = detection_quality(np.array([-3.0, 1.0, 2.0, -1.0, 0.5]), misleading)
    assert quality.auroc == 1.0 and reversed_.auroc == 0.0
    # Precision at the two misleading rows, ranked 4th and 5th: (1/4 + 2/5) / 2.
    assert reversed_.average_precision == pytest.approx(0.325)
    # No removal given: nothing removed, so no precision, and none of the misleading found.
    assert quality.precision is None and quality.recall == 0.0 and quality.n_removed == 0


def test_detection_quality_is_undefined_where_there_is_nothing_to_tell_apart():
    clean = detection_quality(np.arange(4.0), np.zeros(4, dtype=bool), np.array([1]))
    assert clean.auroc is None and clean.precision is None and clean.recall is None
    assert clean.n_removed == 1 and clean.n_misleading_removed == 0
    everything = detection_quality(np.arange(4.0), np.ones(4, dtype=bool), np.array([1]))
    assert everything.auroc is None and everything.average_precision is None
    assert everything.precision == 1.0 and everything.recall == 0.25
    unscored = detection_quality(None, np.array([1, 0, 0], dtype=bool), np.array([0]))
    assert unscored.auroc is None and unscored.precision == 1.0
