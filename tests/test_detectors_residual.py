"""The residual detector: tau - L(z_n) with the chi-square outlier tolerance."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_sets
from scipy.stats import chi2

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.residual import OUTLIER_QUANTILE, outlier_tolerance, residual
from demoscrub.pipeline import fit_policy


def least_squares_losses(states, actions, fit_states, fit_actions):
    """Per-row mean squared error of the ordinary least-squares affine fit, by numpy."""
    design = np.hstack([fit_states, np.ones((len(fit_states), 1))])
    coef, *_ = np.linalg.lstsq(design, fit_actions, rcond=None)
    predicted = np.hstack([states, np.ones((len(states), 1))]) @ coef
    return ((predicted - actions) ** 2).mean(1)


def test_linear_scores_are_tolerance_minus_least_squares_loss():
    train, ref, _ = make_sets(seed=1)
    policy, _ = fit_policy(train, "linear")
    result = residual(policy, train, ref)
    losses = least_squares_losses(train.states, train.actions, train.states, train.actions)
    ratio = chi2(train.action_dim).ppf(OUTLIER_QUANTILE) / chi2(train.action_dim).median()
    expected_tau = np.median(losses) * ratio
    np.testing.assert_allclose(result.score, expected_tau - losses, rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(result.diagnostics["tolerance"], expected_tau, rtol=1e-7)


def test_tolerance_is_exceeded_by_the_stated_share_of_gaussian_errors():
    rng = np.random.default_rng(0)
    for k, sigma in ((3, 0.05), (8, 2.0)):
        losses = (rng.normal(scale=sigma, size=(200_000, k)) ** 2).mean(1)
        exceeded = np.mean(losses > outlier_tolerance(losses, k))
        assert abs(exceeded - (1 - OUTLIER_QUANTILE)) < 0.002, (k, exceeded)


def test_tolerance_ignores_how_wrong_the_outliers_are():
    losses = np.random.default_rng(1).exponential(size=1001)
    worse = losses.copy()
    worse[losses > np.median(losses)] *= 1e6
    assert outlier_tolerance(worse, 4) == outlier_tolerance(losses, 4)


def test_injected_bad_demonstration_is_the_most_negative():
    train, ref, _ = make_sets(n_train=200, bad_frac=0.0, seed=2)
    actions = train.actions.copy()
    actions[17] += 3.0
    train = DemoSet(train.states, actions, ids=train.ids, episodes=train.episodes)
    policy, _ = fit_policy(train, "linear")
    scores = residual(policy, train, ref, seed=5).score
    assert np.argmin(scores) == 17 and scores[17] < 0
    assert np.mean(np.delete(scores, 17) > 0) >= 0.95


def test_the_chi2_quantile_has_its_closed_forms():
    from scipy.special import ndtri

    from demoscrub.detectors.residual import chi2_quantile

    for q in (0.01, 0.5, 0.9, 0.99, 0.999):
        # two degrees of freedom: an exponential of mean 2; one: a squared standard normal
        assert chi2_quantile(q, 2) == pytest.approx(-2 * np.log1p(-q), rel=1e-12)
        assert chi2_quantile(q, 1) == pytest.approx(ndtri((1 + q) / 2) ** 2, rel=1e-10)
    # the median of chi2(k) approaches k (1 - 2 / (9 k))^3
    assert chi2_quantile(0.5, 400) == pytest.approx(400 * (1 - 2 / 3600) ** 3, rel=1e-5)
