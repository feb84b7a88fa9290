"""``cv-forest``: a random forest's held-out residual, whatever the user's policy."""

from __future__ import annotations

import numpy as np
from conftest import make_sets
from test_detectors_select import small_linear_task

from demoscrub.detectors.crossval import cv_residual
from demoscrub.detectors.registry import detect
from demoscrub.handling import algorithm1
from demoscrub.pipeline import fit_policy


def test_it_is_the_forests_cross_validated_residual_and_ignores_the_policy():
    train, ref, _ = make_sets(n_train=160, bad_frac=0.1, seed=2)
    mlp, _ = fit_policy(train, "mlp", seed=0)
    linear, _ = fit_policy(train, "linear", seed=0)
    forest, _ = fit_policy(train, "forest", seed=4)
    scores = detect("cv-forest", mlp, train, ref, seed=4)
    np.testing.assert_array_equal(scores.score, cv_residual(forest, train, ref, seed=4).score)
    np.testing.assert_array_equal(detect("cv-forest", linear, train, ref, seed=4).score,
                                  scores.score)
    assert scores.diagnostics["stand_in"] == "forest"


def test_garbage_episodes_the_mlp_memorises_rank_lowest():
    """The issue's simplest real case: an MLP fits two episodes of random actions in sample as
    well as the clean ones; the forest, refitted without each fold of episodes, cannot. (A
    forest fits the linear map itself only roughly, so Algorithm 1 at 0.10 removes some clean
    rows beside them: the ranking, not the tolerance, is this detector's strength.)"""
    train, ref = small_linear_task()
    mlp, _ = fit_policy(train, "mlp", seed=0)
    scores = detect("cv-forest", mlp, train, ref, seed=0)
    garbage = np.isin(train.episodes, (2, 7))
    lowest = np.argsort(scores.score, kind="stable")[: garbage.sum()]
    assert garbage[lowest].all()
    assert garbage[algorithm1(scores.score, 0.10).removed].sum() == garbage.sum()


def test_above_the_bound_each_tree_grows_on_a_capped_bootstrap_sample(monkeypatch):
    """Past MAX_TREE_ROWS the forest's trees see that many rows each, in the forest itself and
    in every re-fit of its cross-validation; below it the forest is the policy's."""
    from demoscrub.detectors import forest as module
    from demoscrub.policies.estimators import EstimatorModel

    train, ref, _ = make_sets(n_train=160, bad_frac=0.1, seed=2)
    mlp, _ = fit_policy(train, "mlp", seed=0)
    grown = []
    original = EstimatorModel.make_estimator

    def recording(self):
        estimator = original(self)
        grown.append(estimator.get_params()["max_samples"])
        return estimator

    monkeypatch.setattr(EstimatorModel, "make_estimator", recording)
    assert detect("cv-forest", mlp, train, ref).diagnostics["max_samples"] is None
    assert set(grown) == {None}
    monkeypatch.setattr(module, "MAX_TREE_ROWS", 40)
    grown.clear()
    scores = detect("cv-forest", mlp, train, ref)
    assert scores.diagnostics["max_samples"] == 40 / 160
    assert len(grown) >= 7 and set(grown) == {40 / 160}
