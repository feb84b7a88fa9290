"""Cross-validated residuals: folds of whole episodes, held-out least squares, memorisers."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import make_sets
from test_detectors_residual import least_squares_losses

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.crossval import CrossvalOptions, cv_residual, fold_assignment
from demoscrub.detectors.refit import refit_residual, trimmed_rows
from demoscrub.detectors.residual import outlier_tolerance
from demoscrub.errors import DemoscrubError
from demoscrub.metrics import detection_quality
from demoscrub.pipeline import fit_policy


def test_folds_hold_whole_episodes_and_cover_every_fold():
    train, _, _ = make_sets(n_train=300, seed=1)
    fold = fold_assignment(train, 5, seed=3)
    for episode in np.unique(train.episodes):
        assert len(set(fold[train.episodes == episode])) == 1
    counts = np.bincount(fold)
    assert len(counts) == 5 and counts.min() > 0
    assert counts.max() - counts.min() <= 5  # episodes of 5 rows, dealt round-robin
    np.testing.assert_array_equal(fold, fold_assignment(train, 5, seed=3))
    assert not np.array_equal(fold, fold_assignment(train, 5, seed=4))


def test_folds_without_episodes_are_rows_and_one_episode_is_refused():
    train, _, _ = make_sets(n_train=20, seed=1)
    rows = DemoSet(train.states, train.actions)
    assert np.bincount(fold_assignment(rows, 3)).tolist() == [7, 7, 6]
    single = DemoSet(train.states, train.actions, episodes=np.zeros(20, int), source="one.csv")
    with pytest.raises(DemoscrubError, match="one.csv: cross-validation needs at least 2"):
        fold_assignment(single, 5)


def test_linear_scores_are_held_out_least_squares():
    train, ref, _ = make_sets(seed=6)
    policy, _ = fit_policy(train, "linear")
    kept = trimmed_rows(refit_residual(policy, train, ref).score)
    fold = fold_assignment(train, 5, seed=2)
    losses = np.empty(len(train))
    for f in range(5):
        fit = kept & (fold != f)
        losses[fold == f] = least_squares_losses(
            train.states[fold == f],
            train.actions[fold == f],
            np.vstack([train.states[fit], ref.states]),
            np.vstack([train.actions[fit], ref.actions]),
        )
    tau = outlier_tolerance(losses[kept], train.action_dim)
    result = cv_residual(policy, train, ref, seed=2)
    np.testing.assert_allclose(result.score, tau - losses, rtol=1e-7, atol=1e-10)
    assert result.diagnostics["n_trimmed"] == int((~kept).sum())


def test_finds_what_a_memorising_policy_fits():
    """200 demonstrations, 600 action values, a 1.3k-parameter MLP: in-sample residuals miss
    misleading demonstrations the policy fits; held-out ones find them."""
    train, ref, bad = make_sets(n_train=200, n_ref=80, bad_frac=0.1, seed=2)
    misleading = np.isin(np.arange(len(train)), bad)
    policy, _ = fit_policy(train, "mlp")
    in_sample = detection_quality(-refit_residual(policy, train, ref).score, misleading)
    held_out = detection_quality(-cv_residual(policy, train, ref).score, misleading)
    assert held_out.auroc >= 0.97
    assert held_out.auroc > in_sample.auroc + 0.03


def test_deterministic_and_the_policy_is_left_unchanged():
    train, ref, _ = make_sets(n_train=100, n_ref=30, seed=5)
    policy, _ = fit_policy(train, "mlp", hidden=(4,), max_iter=30)
    theta = torch.cat([p.detach().clone().reshape(-1) for p in policy.module.parameters()])
    one = cv_residual(policy, train, ref, CrossvalOptions(max_iter=20), seed=1).score
    two = cv_residual(policy, train, ref, CrossvalOptions(max_iter=20), seed=1).score
    np.testing.assert_array_equal(one, two)
    after = torch.cat([p.detach().reshape(-1) for p in policy.module.parameters()])
    assert torch.equal(theta, after)
