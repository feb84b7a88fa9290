"""The loo detector: leave-one-episode-out effects on the reference loss from re-fits, exact for few
episodes and a ridge regression on sampled drops for many, for any policy that can be re-fitted."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import make_sets
from sklearn.linear_model import Ridge

from demoscrub.cli.main import cli
from demoscrub.data.io import write_demoset
from demoscrub.detectors import detect
from demoscrub.detectors.loo import LooOptions, drop_effects, sampled_drops
from demoscrub.errors import DemoscrubError
from demoscrub.policies.fit import fit_policy

RIDGE = "sklearn:sklearn.linear_model.Ridge"


def reference_loss(predicted, reference):
    return float(((predicted - reference.actions) ** 2).mean())


def test_exact_effects_are_the_reference_loss_change_of_refits_without_each_episode():
    train, ref, _ = make_sets(n_train=100, n_ref=40, seed=1)
    policy, _ = fit_policy(train, RIDGE, seed=0)
    scores = detect("loo", policy, train, ref)
    assert scores.diagnostics["exact"] and scores.diagnostics["refits"] == 21
    mean, scale = policy.module.state_mean_, policy.module.state_scale_

    def loss_without(episode):
        keep = train.episodes != episode
        fitted = Ridge(random_state=0).fit((train.states[keep] - mean) / scale, train.actions[keep])
        return reference_loss(fitted.predict((ref.states - mean) / scale), ref)

    control = loss_without(None)
    for episode in np.unique(train.episodes):
        rows = train.episodes == episode
        np.testing.assert_allclose(
            scores.score[rows], (loss_without(episode) - control) / rows.sum(), rtol=1e-9,
            atol=1e-15,
        )


def test_a_network_s_exact_effects_are_its_least_squares_refits_without_each_row():
    train, ref, _ = make_sets(n_train=30, n_ref=20, seed=2)
    train.episodes = None
    policy, _ = fit_policy(train, "linear")
    scores = detect("loo", policy, train, ref).score
    x = np.column_stack([train.states, np.ones(len(train))])
    x_ref = np.column_stack([ref.states, np.ones(len(ref))])

    def loss_without(row):
        keep = np.arange(len(train)) != row
        coef = np.linalg.lstsq(x[keep], train.actions[keep], rcond=None)[0]
        return reference_loss(x_ref @ coef, ref)

    expected = [loss_without(n) - loss_without(None) for n in range(len(train))]
    np.testing.assert_allclose(scores, expected, rtol=1e-6, atol=1e-12)


def test_without_episodes_bad_rows_score_negative_and_good_ones_positive():
    train, ref, bad = make_sets(n_train=240, bad_frac=0.1, seed=6)
    train.episodes = None
    policy, _ = fit_policy(train, "linear")
    scores = detect("loo", policy, train, ref, refits=300)
    assert scores.diagnostics["exact"] and scores.diagnostics["groups"] == 240
    misleading = np.isin(np.arange(len(train)), bad)
    assert np.mean(scores.score[misleading] < 0) >= 0.9
    assert np.median(scores.score[~misleading]) > 0


def test_sampled_effects_follow_the_exact_ones_with_as_many_refits_as_episodes():
    train, ref, _ = make_sets(n_train=300, n_ref=100, seed=0)
    policy, _ = fit_policy(train, RIDGE, seed=0)
    exact = detect("loo", policy, train, ref)
    sampled = detect("loo", policy, train, ref, refits=60)
    assert exact.diagnostics["exact"] and not sampled.diagnostics["exact"]
    assert sampled.diagnostics["refits"] == 60
    per_episode = [np.bincount(train.episodes, s.score) for s in (exact, sampled)]
    assert np.corrcoef(*per_episode)[0, 1] >= 0.9


def test_the_regression_recovers_additive_effects_when_the_refits_outnumber_the_groups():
    rng = np.random.default_rng(0)
    effects = rng.normal(size=20)
    drops = sampled_drops(20, 400, 0.3, seed=1)
    losses = 0.7 + drops @ effects
    estimate, seen = drop_effects(losses, drops)
    assert seen.all()
    np.testing.assert_allclose(estimate, effects, atol=0.02 * np.abs(effects).max())


def test_a_group_no_refit_dropped_scores_zero_with_a_warning():
    drops = sampled_drops(5, 30, 0.3, seed=0)
    drops[:, 2] = False
    estimate, seen = drop_effects(np.random.default_rng(0).normal(size=30), drops)
    assert estimate[2] == 0 and not seen[2] and seen[[0, 1, 3, 4]].all()
    train, ref, _ = make_sets(n_train=200, n_ref=30, seed=3)
    policy, _ = fit_policy(train, RIDGE)
    warnings = detect("loo", policy, train, ref, refits=3, drop_share=0.01).diagnostics["warnings"]
    assert "re-fits: their score is 0 (give more --refits)" in warnings[0]


@pytest.mark.parametrize(
    ("options", "message"),
    [({"refits": 1}, "refits must be at least 2"), ({"drop_share": 1.0}, "drop_share must lie")],
)
def test_options_out_of_range_are_refused(options, message):
    with pytest.raises(DemoscrubError, match=message):
        LooOptions(**options)


def test_refits_on_the_command_line_reach_loo_and_are_refused_elsewhere(tmp_path):
    train, ref, _ = make_sets(n_train=60, n_ref=20, seed=4)
    write_demoset(train, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")
    common = [str(tmp_path / "train.csv"), str(tmp_path / "ref.csv"), "--policy", "knn",
              "--out", str(tmp_path / "s.csv"), "-q"]
    result = CliRunner().invoke(cli, ["influence", *common, "--detector", "loo", "--refits", "5",
                                      "--json"])
    assert result.exit_code == 0, result.output
    assert '"refits": 5' in result.stdout and '"exact": false' in result.stdout
    result = CliRunner().invoke(cli, ["influence", *common, "--detector", "residual",
                                      "--refits", "5"])
    assert result.exit_code == 2
    [line] = result.stderr.splitlines()
    assert "detector 'residual' has no option 'refits'" in line
