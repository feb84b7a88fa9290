"""Re-fit and re-score: a trimmed, reference-anchored re-fit, then the residual detector."""

from __future__ import annotations

import numpy as np
import torch
from conftest import make_sets
from test_detectors_residual import least_squares_losses

from demoscrub.detectors.refit import RefitOptions, refit_residual, trimmed_rows
from demoscrub.detectors.residual import outlier_tolerance, residual
from demoscrub.metrics import detection_quality
from demoscrub.pipeline import fit_policy


def test_trimmed_rows_drop_negatives_but_keep_a_majority():
    scores = np.array([1.0, -2.0, 0.0, -0.5, 3.0])
    np.testing.assert_array_equal(trimmed_rows(scores), [True, False, True, False, True])
    mostly_negative = np.array([-1.0, -4.0, -2.0, -3.0, 1.0])
    kept = trimmed_rows(mostly_negative)
    np.testing.assert_array_equal(kept, [True, False, True, False, True])


def test_linear_refit_is_least_squares_on_kept_rows_and_reference():
    train, ref, _ = make_sets(seed=3)
    policy, _ = fit_policy(train, "linear")
    first = residual(policy, train, ref).score
    kept = trimmed_rows(first)
    result = refit_residual(policy, train, ref)
    losses = least_squares_losses(
        train.states,
        train.actions,
        np.vstack([train.states[kept], ref.states]),
        np.vstack([train.actions[kept], ref.actions]),
    )
    tau = outlier_tolerance(losses[kept], train.action_dim)
    np.testing.assert_allclose(result.score, tau - losses, rtol=1e-7, atol=1e-10)
    assert result.diagnostics["rounds"][0]["n_trimmed"] == int((~kept).sum())


def test_refit_finds_more_when_the_policy_is_misled():
    train, ref, bad = make_sets(n_train=400, bad_frac=0.3, seed=4)
    misleading = np.isin(np.arange(len(train)), bad)
    policy, _ = fit_policy(train, "linear")
    before = detection_quality(-residual(policy, train, ref).score, misleading).auroc
    after = detection_quality(-refit_residual(policy, train, ref).score, misleading).auroc
    assert after > before
    assert after >= 0.95


def test_deterministic_and_the_policy_is_left_unchanged():
    train, ref, _ = make_sets(n_train=100, n_ref=30, seed=5)
    policy, _ = fit_policy(train, "mlp", hidden=(4,), max_iter=30)
    theta = torch.cat([p.detach().clone().reshape(-1) for p in policy.module.parameters()])
    one = refit_residual(policy, train, ref, RefitOptions(max_iter=20), seed=1).score
    two = refit_residual(policy, train, ref, RefitOptions(max_iter=20)).score
    np.testing.assert_array_equal(one, two)
    after = torch.cat([p.detach().reshape(-1) for p in policy.module.parameters()])
    assert torch.equal(theta, after)
