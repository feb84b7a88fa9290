"""The reproduction's experiment runners: trainings, the refit cache, baselines, fidelity, and one
whole regime on a tiny benchmark."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from demoscrub.data.demoset import DemoSet
from demoscrub.experiments import paper as ex
from demoscrub.experiments.generator import MISLEADING_SHARES, NaoBenchmark, generate_benchmark
from demoscrub.experiments.results import RegimeResult
from demoscrub.handling import algorithm1
from demoscrub.pipeline import compute_influence, fit_policy

TINY = ex.Settings(small=True, base_iter=30, refit_iter=5, fidelity_size=5, fidelity_iter=5,
                   residual_folds=3, poses=2, gallery=3)


def tiny_benchmark(regime: str = "sessions", train: int = 160, reference: int = 96,
                   test: int = 64) -> NaoBenchmark:
    """The first rows (whole episodes) of the small benchmark's sets."""
    bench = generate_benchmark(regime, small=True, seed=0)
    rows = np.arange(train)
    return NaoBenchmark(
        clean=bench.clean.subset(rows),
        corrupted={s: bench.corrupted[s].subset(rows) for s in MISLEADING_SHARES},
        labels={s: bench.labels[s].iloc[rows].reset_index(drop=True) for s in MISLEADING_SHARES},
        reference=bench.reference.subset(np.arange(reference)),
        test=bench.test.subset(np.arange(test)),
        regime=regime, seed=0, truth=bench.truth[rows],
    )


@pytest.fixture(scope="module")
def tiny_results():
    return ex.run_regime(tiny_benchmark(), policy="linear", settings=TINY, seed=0)


def linear_data(n=80, seed=0):
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n, 3))
    actions = states @ rng.normal(size=(3, 2)) + 0.1 * rng.normal(size=(n, 2))
    return DemoSet(states, actions, episodes=np.arange(n) // 4)


def parameters(policy) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in policy.module.parameters()])


def test_a_strong_proximal_term_keeps_the_parameters_at_the_start():
    data = linear_data()
    start, _ = fit_policy(data.subset(np.arange(40)), "mlp", hidden=(4,), max_iter=20)
    moved = ex.refit(start, data, max_iter=50, proximal=1e6)
    assert torch.allclose(parameters(start), parameters(moved), atol=1e-4)
    assert not torch.allclose(parameters(start), parameters(ex.refit(start, data, max_iter=50)),
                              atol=1e-4)


def test_refit_stays_within_its_iteration_budget():
    data = linear_data()
    base, _ = fit_policy(data, "mlp", hidden=(4,), max_iter=5, polish=False)
    assert 0 < base.info["derivation"]["iterations"] <= 5
    assert 0 < ex.refit(base, data, max_iter=7).info["derivation"]["iterations"] <= 7


def test_refit_warm_starts_and_leaves_the_base_policy_untouched():
    data = linear_data()
    base, _ = fit_policy(data, "linear")
    weights = [p.detach().clone() for p in base.module.parameters()]
    again = ex.refit(base, data.subset(np.arange(40)), max_iter=100)
    assert all(torch.equal(w, p) for w, p in zip(weights, base.module.parameters(), strict=True))
    assert again.info["warm_start"] and again.info["n_train"] == 40


def test_refit_cache_trains_each_removal_set_once():
    data = linear_data()
    base, _ = fit_policy(data, "linear")
    cache = ex.RefitCache(base, data, max_iter=20)
    assert cache.policy(np.array([], dtype=int)) is base
    first = cache.policy(np.array([3, 1, 2]))
    assert cache.policy(np.array([2, 3, 1])) is first
    cache.policy(np.array([4]))
    assert cache.trainings == 2


def test_cross_validated_residuals_hold_out_whole_episodes():
    # Every episode is two identical captures; one episode's action is wrong. Folds by row would
    # let its twin vouch for it (a distance-weighted k-NN copies an exact duplicate).
    rng = np.random.default_rng(0)
    states = np.repeat(rng.normal(size=(40, 2)), 2, axis=0)
    actions = states @ np.array([[1.0], [-1.0]])
    actions[[10, 11]] += 5.0
    episodes = np.repeat(np.arange(40), 2)
    residuals = ex.cross_validated_residuals(states, actions, episodes, folds=5, neighbours=3,
                                             seed=0)
    assert set(np.argsort(-residuals)[:2]) == {10, 11}


def test_baseline_removals_remove_the_same_count_and_are_seeded():
    influence = np.array([-3.0, 2.0, -1.0, 0.5, -0.2, 4.0])
    losses = np.array([0.1, 0.2, 9.0, 0.3, 0.4, 0.5])
    residuals = np.array([7.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    strategies = ex.baseline_removals(influence, 2, losses, residuals, seed=0)
    assert list(strategies["highest training loss"][0]) == [2, 5]
    assert list(strategies["cross-validated k-NN residual"][0]) == [0, 5]
    assert list(strategies["remove all negative"][0]) == [0, 2, 4]
    again = ex.baseline_removals(influence, 2, losses, residuals, seed=0)
    assert np.array_equal(strategies["random (same count)"][0], again["random (same count)"][0])
    assert len(strategies["random (same count)"][0]) == 2


def test_fidelity_sample_spans_the_extremes():
    influence = np.linspace(-1.0, 1.0, 101)
    sample = ex.fidelity_sample(influence, 10, seed=0)
    assert len(set(sample)) == 10
    assert {0, 1, 2, 3} <= set(sample) and {99, 100} <= set(sample)


def test_proximal_leave_one_out_matches_the_damped_influence(small_sets):
    train, reference, _ = small_sets
    train = train.subset(np.arange(120))
    policy, _ = fit_policy(train, "linear")
    result = compute_influence(policy, train, reference, damping=1e-3)
    fidelity = ex.influence_fidelity(policy, train, reference, result.influence, 1e-3, size=6,
                                     max_iter=100, seed=0)
    assert fidelity.proximal.pearson > 0.99
    assert fidelity.proximal.sign_agreement == 1.0
    # First order in the removal: within a fifth for the outliers, whose removal moves theta most.
    scale = np.abs(fidelity.predicted).max()
    assert np.allclose(fidelity.proximal.actual, fidelity.predicted, rtol=0.2,
                       atol=0.01 * scale)


def test_angle_error_correlation():
    influence = -np.array([1.0, 2.0, 3.0, 4.0, 0.5])
    misleading = np.array([1, 1, 1, 1, 0], dtype=bool)
    assert ex.angle_error_correlation(influence, misleading, np.array([1.0, 2, 3, 4, 9])) == 1.0
    assert ex.angle_error_correlation(influence, misleading & (np.arange(5) < 2),
                                      np.arange(5.0)) is None


def test_alpha_sweep_trains_once_per_distinct_removal(small_sets):
    train, reference, bad = small_sets
    policy, _ = fit_policy(train, "linear")
    influence = compute_influence(policy, train, reference).influence
    cache = ex.RefitCache(policy, train, max_iter=10)
    misleading = np.isin(np.arange(len(train)), bad)
    table = ex.alpha_sweep(influence, cache, reference, misleading)
    assert [row.alpha for row in table] == list(ex.ALPHAS)
    assert (np.diff([row.n_removed for row in table]) <= 0).all()
    distinct = {len(algorithm1(influence, a).removed) for a in ex.ALPHAS} - {0}
    assert cache.trainings == len(distinct)


def test_run_regime_reports_every_experiment(tiny_results):
    result = tiny_results
    assert list(result.sets) == ["00", "02", "04", "08", "16", "32"]
    assert [row.alpha for row in result.table_iii] == list(ex.ALPHAS)
    assert list(result.baselines) == list(result.sets)
    for tag, s in result.sets.items():
        influence = result.arrays.influence[tag]
        assert len(influence) == s.n_train == 160
        assert s.after.n_removed == len(algorithm1(influence, ex.PAPER_ALPHA).removed)
        assert s.oracle.n_removed == s.n_misleading
        assert 0.0 <= s.covariate_shift.auc <= 1.0
        assert len(result.arrays.test_errors[tag].after) == 64
        assert len(result.baselines[tag]) == 4
        assert all(b.outcome.n_removed == b.detection.n_removed for b in result.baselines[tag])
    clean = result.sets["00"]
    assert clean.oracle == clean.before
    assert result.alpha_selection.alpha in ex.ALPHAS
    assert len(result.fidelity.rows) == TINY.fidelity_size
    assert result.imitation.keypoints.shape == (TINY.poses, 6, 2)
    assert len(result.gallery.rows) == TINY.gallery


def test_run_regime_is_deterministic(tiny_results):
    again = ex.run_regime(tiny_benchmark(), policy="linear", settings=TINY, seed=0)
    for tag in again.sets:
        assert np.array_equal(again.arrays.influence[tag], tiny_results.arrays.influence[tag])
    assert again.table_iii == tiny_results.table_iii


def test_regime_results_travel_between_processes(tiny_results):
    # The worker processes of experiments.reproduce return them pickled.
    again = pickle.loads(pickle.dumps(tiny_results))
    assert isinstance(again, RegimeResult)
    assert again.sets == tiny_results.sets and again.table_iii == tiny_results.table_iii
