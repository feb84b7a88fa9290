"""Episode-level residuals: a careless episode, a little wrong on every row, stands out whole."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_sets
from sklearn.metrics import roc_auc_score

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.pooled import cv_episode, episode_means, episode_scores
from demoscrub.errors import DemoscrubError
from demoscrub.pipeline import fit_policy


def test_episode_means_are_the_mean_of_each_rows_episode():
    losses = np.array([1.0, 3.0, 10.0, 2.0, 4.0])
    episodes = np.array(["b", "b", "a", "c", "c"])
    np.testing.assert_allclose(episode_means(losses, episodes), [2, 2, 10, 3, 3])


def test_the_tolerance_is_exp_of_median_plus_z_mad_of_the_log_means():
    rng = np.random.default_rng(0)
    means = np.exp(rng.normal(0.0, 0.3, size=400))
    episodes = np.repeat(np.arange(400), 3)
    scores, tolerance = episode_scores(np.repeat(means, 3), episodes)
    logs = np.log(means)
    mad = np.median(np.abs(logs - np.median(logs)))
    assert tolerance == pytest.approx(np.exp(np.median(logs) + 1.959964 * 1.4826 * mad), rel=1e-6)
    # About 2.5 % of correct episodes lie beyond it, as for the row-level rule.
    assert 0.01 < np.mean(scores[::3] < 0) < 0.05


def careless_sets(seed=0):
    """A linear task in episodes of 10 rows; 5 of 60 training episodes from a careless operator,
    whose noise (2.5x the others') leaves single rows overlapping with correct ones."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(4, 3))
    states = rng.normal(size=(700, 4))
    actions = states @ w + 0.1 * rng.normal(size=(700, 3))
    episodes = np.repeat(np.arange(70), 10)
    careless = np.isin(episodes, rng.choice(60, 5, replace=False))
    actions[careless] += 0.23 * rng.normal(size=(careless.sum(), 3))
    demos = DemoSet(states, actions, ids=np.arange(700).astype(str), episodes=episodes)
    train, ref = demos.subset(episodes < 60), demos.subset(episodes >= 60)
    return train, ref, careless[episodes < 60]


def test_a_careless_episode_is_found_by_its_mean_where_its_rows_are_not():
    train, ref, careless = careless_sets()
    policy, _ = fit_policy(train, "linear")
    pooled = cv_episode(policy, train, ref).score
    from demoscrub.detectors.crossval import cv_residual

    row = cv_residual(policy, train, ref).score
    assert roc_auc_score(careless, -pooled) > 0.99
    assert roc_auc_score(careless, -pooled) > roc_auc_score(careless, -row) + 0.05
    assert (pooled[careless] < 0).all()


def test_without_episodes_the_pooled_detector_is_refused_with_a_reason():
    train, ref, _ = make_sets(n_train=60, seed=1)
    flat = DemoSet(train.states, train.actions)
    policy, _ = fit_policy(flat, "linear")
    with pytest.raises(DemoscrubError, match="needs an 'episode' column"):
        cv_episode(policy, flat, ref)
