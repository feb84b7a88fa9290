"""The careless-operator detector: episodes rough from frame to frame are flagged, whole."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.special import ndtri

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.jitter import (
    CUT_SHIFT,
    CUT_SPREAD,
    SHORTH_TO_STD,
    episode_jitter,
    frame_jitter,
    jitter,
    jitter_scores,
    reweighted_tolerance,
    shorth_tolerance,
)
from demoscrub.detectors.pooled import episode_tolerance
from demoscrub.errors import DemoscrubError


def smooth_episodes(n_episodes: int = 60, frames: int = 10, careless=(), seed: int = 0):
    """Predictions moving smoothly over each episode; actions off them by a demonstrator's steady
    error and small noise, or by large noise in the ``careless`` episodes."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[None, :, None]
    phase, speed = rng.uniform(0, 6, (n_episodes, 1, 4)), rng.uniform(0.2, 0.5, (n_episodes, 1, 4))
    predictions = np.sin(phase + speed * t).reshape(-1, 4)
    episodes = np.repeat(np.arange(n_episodes), frames)
    noise = np.where(np.isin(episodes, careless), 0.35, rng.uniform(0.04, 0.12, n_episodes)[
        episodes])
    steady = rng.normal(0, 0.1, (n_episodes, 4))[episodes]
    actions = predictions + steady + noise[:, None] * rng.standard_normal(predictions.shape)
    return actions, predictions, episodes


def test_the_frame_jitter_is_the_deviation_from_the_neighbours_in_closed_form():
    residual = np.array([[0.0, 1.0], [2.0, 1.0], [1.0, 4.0], [3.0, 0.0], [1.0, 1.0], [5.0, 2.0]])
    episodes = np.array([0, 0, 0, 1, 1, 2])
    deviation = np.array([residual[0] - residual[1], residual[1] - (residual[0] + residual[2]) / 2,
                          residual[2] - residual[1], residual[3] - residual[4],
                          residual[4] - residual[3]])
    noise = deviation / np.sqrt([2, 1.5, 2, 2, 2])[:, None]
    spread = 1.4826 * np.median(np.abs(noise - np.median(noise, 0)), 0)
    expected = ((noise / spread) ** 2).mean(1)
    got = frame_jitter(residual, np.zeros_like(residual), episodes)
    np.testing.assert_allclose(got[:5], expected)
    assert np.isnan(got[5])  # an episode of one frame


def test_episodes_interleaved_in_the_table_score_as_if_apart():
    actions, predictions, episodes = smooth_episodes(careless=[2, 7])
    # Rows dealt round-robin over the episodes, each episode's frames still in time order.
    order = np.argsort(np.tile(np.arange(10), 60), kind="stable")
    apart, _ = episode_jitter(actions, predictions, episodes)
    mixed, _ = episode_jitter(actions[order], predictions[order], episodes[order])
    np.testing.assert_allclose(mixed, apart[order])


def test_a_steady_error_of_an_episode_changes_no_jitter():
    actions, predictions, episodes = smooth_episodes()
    offset = np.random.default_rng(1).normal(0, 0.5, (60, 4))[episodes]
    np.testing.assert_allclose(frame_jitter(actions + offset, predictions, episodes),
                               frame_jitter(actions, predictions, episodes), atol=1e-12)


def test_independent_noise_has_jitter_one():
    rng = np.random.default_rng(2)
    predictions = np.zeros((20000, 3))
    actions = rng.normal(0, 0.3, predictions.shape)
    j = frame_jitter(actions, predictions, np.repeat(np.arange(2000), 10))
    assert abs(np.mean(j) - 1) < 0.05


def test_the_shorth_tolerance_in_closed_form():
    logs = np.array([0.0, 0.1, 0.2, 0.3, 5.0, 6.0, 7.0])
    # Halves of 4 of 7: [0, 0.3] is the shortest, centre 0.15, half-width 0.15; n = 7.
    expected = np.exp(0.15 + ndtri(0.975) * SHORTH_TO_STD * (1 + 5 / 6) * 0.15)
    np.testing.assert_allclose(shorth_tolerance(np.exp(logs)), expected)
    np.testing.assert_allclose(SHORTH_TO_STD * ndtri(0.75), 1.0)


def test_careless_episodes_and_only_they_are_flagged_whole():
    careless = np.arange(6)
    actions, predictions, episodes = smooth_episodes(careless=careless)
    scores, _ = episode_jitter(actions, predictions, episodes)
    flagged = np.unique(episodes[scores < 0])
    # Ordinary demonstrators' noise spans 0.04-0.12, a careless one's is 0.35.
    assert set(flagged) <= set(careless) and len(flagged) >= 5
    # Each row has its episode's score.
    assert (pd.Series(scores).groupby(episodes).nunique() == 1).all()


@pytest.mark.parametrize("seed", range(5))
def test_with_a_third_careless_the_reweighted_shortest_half_still_finds_them(seed):
    """Why the shortest half: the median and MAD move toward contamination on one side; why
    reweighted: the shortest half of all the episodes is wider than a correct half."""
    careless = np.arange(20)
    actions, predictions, episodes = smooth_episodes(careless=careless, seed=seed)
    scores, _ = episode_jitter(actions, predictions, episodes)
    flagged = np.isin(np.arange(60), episodes[scores < 0])
    # The rule puts 2.5 % of the 40 correct episodes beyond it, 1 on average.
    assert flagged[20:].sum() <= 2
    assert flagged[careless].mean() >= 0.9
    per_episode = pd.Series(frame_jitter(actions, predictions, episodes)).groupby(
        episodes).median().to_numpy()
    median_rule = episode_tolerance(per_episode, np.arange(60))
    shorth = per_episode[careless] > shorth_tolerance(per_episode)
    assert (per_episode[careless] > median_rule).sum() <= shorth.sum() <= flagged[careless].sum()


def test_the_reweighted_tolerance_is_its_own_fixed_point():
    rng = np.random.default_rng(3)
    values = np.exp(np.concatenate([rng.normal(0.0, 0.4, 60), rng.normal(1.5, 0.3, 30)]))
    tolerance = reweighted_tolerance(values)
    logs = np.log(values)
    within = logs[logs <= np.log(tolerance)]
    spread = within.std(ddof=1) / CUT_SPREAD
    expected = np.exp(within.mean() + spread * (CUT_SHIFT + ndtri(0.975)))
    np.testing.assert_allclose(tolerance, expected)
    assert tolerance < shorth_tolerance(values)


def test_on_a_clean_normal_sample_the_reweighted_rule_flags_its_share():
    """The cut normal's mean and spread in closed form: a whole sample is cut where it belongs."""
    logs = np.random.default_rng(4).normal(0.2, 0.5, 200_000)
    tolerance = reweighted_tolerance(np.exp(logs))
    np.testing.assert_allclose(np.log(tolerance), 0.2 + 0.5 * ndtri(0.975), atol=0.01)
    assert abs((logs > np.log(tolerance)).mean() - 0.025) < 0.002


def test_one_glitch_in_an_episode_does_not_raise_it():
    actions, predictions, episodes = smooth_episodes()
    before, _ = episode_jitter(actions, predictions, episodes)
    actions[35] += 2.0  # frame 5 of episode 3
    after, _ = episode_jitter(actions, predictions, episodes)
    assert after[35] > 0 and after[35] > 0.8 * before[35]


def test_identical_views_of_every_frame_score_as_one_view():
    actions, predictions, episodes = smooth_episodes(careless=[4, 9])
    single, _ = episode_jitter(actions, predictions, episodes)
    views = 3
    demos = DemoSet(np.zeros((len(actions) * views, 1)), np.repeat(actions, views, axis=0),
                    episodes=np.repeat(episodes, views),
                    extra=pd.DataFrame({"frame": np.repeat(np.tile(np.arange(10), 60), views)}))
    scores, _ = jitter_scores(demos, np.repeat(predictions, views, axis=0))
    np.testing.assert_allclose(scores, np.repeat(single, views))


def test_the_detector_needs_episodes_of_several_frames():
    demos = DemoSet(np.zeros((6, 1)), np.zeros((6, 2)))
    with pytest.raises(DemoscrubError, match="jitter needs episodes of more than one frame"):
        jitter(None, demos, demos)


def careless_table(seed: int = 0):
    """A linear task, 40 episodes of 10 frames, episodes 3 and 17 by a careless operator; and
    a careful reference set of 12 episodes."""
    rng = np.random.default_rng(seed)
    weights = rng.normal(size=(3, 2))

    def recorded(episodes, careless=()):
        states = rng.normal(size=(len(episodes), 3))
        noise = np.where(np.isin(episodes, careless), 0.35, 0.05)
        actions = states @ weights + noise[:, None] * rng.standard_normal((len(episodes), 2))
        return DemoSet(states, actions, episodes=episodes)

    return recorded(np.repeat(np.arange(40), 10), (3, 17)), recorded(np.repeat(np.arange(12), 10))


def test_clean_tells_the_teacher_of_the_rough_episodes_it_keeps(tmp_path):
    from click.testing import CliRunner

    from demoscrub.cli.main import cli
    from demoscrub.data.io import write_demoset
    from demoscrub.pipeline import clean, fit_policy

    train, ref = careless_table()
    policy, _ = fit_policy(train, "linear")
    rough = jitter(policy, train, ref).score < 0
    np.testing.assert_array_equal(np.unique(train.episodes[rough]), [3, 17])
    options = {"candidates": ("cv-residual",)}  # jitter's own proposals are not weighed
    outcome = clean(train, ref, policy, detector_options=options, group_by=None)
    d = outcome.scores.diagnostics
    assert d["rough_kept_rows"] == (rough & outcome.kept_rows).sum() > 0
    assert d["rough_kept_episodes"] == len(np.unique(train.episodes[rough & outcome.kept_rows]))
    write_demoset(train, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")
    done = CliRunner().invoke(cli, ["clean", str(tmp_path / "train.csv"), str(tmp_path / "ref.csv"),
                                    "--policy", "linear", "--candidates", "cv-residual",
                                    "--out", str(tmp_path / "kept.csv")])
    assert done.exit_code == 0, done.output
    assert f"kept {d['rough_kept_rows']} rows of {d['rough_kept_episodes']} episodes as rough" in (
        done.output)
