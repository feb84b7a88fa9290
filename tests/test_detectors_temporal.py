"""The lag detector: a frame recording another frame's action is flagged, with its shift."""

from __future__ import annotations

import numpy as np
import pytest

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.temporal import (
    MAX_SHIFT,
    TemporalOptions,
    lag_scores,
    teacher_shift,
    temporal,
    threshold,
)
from demoscrub.errors import DemoscrubError


def moving_episodes(n_episodes: int = 40, frames: int = 12, seed: int = 0):
    """Predictions that move smoothly over each episode and actions that are them plus noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[None, :, None]
    phase, speed = rng.uniform(0, 6, (n_episodes, 1, 4)), rng.uniform(0.3, 0.6, (n_episodes, 1, 4))
    predictions = np.sin(phase + speed * t).reshape(-1, 4)
    actions = predictions + rng.normal(0, 0.05, predictions.shape)
    episodes = np.repeat(np.arange(n_episodes), frames)
    return actions, predictions, episodes


def test_frames_recording_a_later_frames_action_are_flagged_with_that_shift():
    actions, predictions, episodes = moving_episodes()
    lagged = np.arange(12 * 5 + 3, 12 * 5 + 7)  # frames 3-6 of episode 5
    actions[lagged] = predictions[lagged + 2] + (actions[lagged] - predictions[lagged])
    scores, shifts = lag_scores(actions, predictions, episodes)
    assert (scores[lagged] < 0).all()
    assert (shifts[lagged] == 2).all()
    # Honest frames far from the lag are not flagged beyond the test's level.
    honest = np.setdiff1d(np.arange(len(scores)), np.arange(12 * 5, 12 * 6))
    assert (scores[honest] < 0).mean() < 0.05


def test_a_still_pose_is_never_flagged_whatever_its_actions():
    # Without motion every shift predicts the same action: there is no evidence of a lag.
    actions, predictions, episodes = moving_episodes()
    predictions[:12] = predictions[0]
    actions[:12] = predictions[0] + np.random.default_rng(1).normal(0, 0.5, (12, 4))
    scores, _ = lag_scores(actions, predictions, episodes)
    assert (scores[:12] == threshold(MAX_SHIFT)).all()


def test_only_the_order_within_an_episode_matters():
    actions, predictions, episodes = moving_episodes(seed=2)
    actions[30:34] = predictions[33:37]
    scores, shifts = lag_scores(actions, predictions, episodes)
    # Interleave the episodes' rows in the file, keeping each episode's frames in order.
    order = np.lexsort((episodes, np.tile(np.arange(12), 40)))
    mixed_scores, mixed_shifts = lag_scores(actions[order], predictions[order], episodes[order])
    np.testing.assert_allclose(mixed_scores, scores[order], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(mixed_shifts, shifts[order])


class Predicting:
    """A stand-in for a trained policy: fixed predictions for the rows it is given."""

    def __init__(self, predictions: np.ndarray) -> None:
        self.predictions = predictions

    def predict(self, states, filtered=True):
        return self.predictions


def test_the_detector_needs_episodes_of_more_than_one_frame():
    actions, predictions, episodes = moving_episodes(n_episodes=3)
    names = ([f"s{i}" for i in range(4)], [f"a{i}" for i in range(4)])
    rows = DemoSet(predictions, actions, *names, episodes=np.arange(len(actions)))
    with pytest.raises(DemoscrubError, match="episodes of more than one frame"):
        temporal(Predicting(predictions), rows, rows)
    episodic = DemoSet(predictions, actions, *names, episodes=episodes)
    scores = temporal(Predicting(predictions), episodic, episodic)
    assert scores.diagnostics["n_train"] == len(actions)


def test_an_even_window_is_refused():
    with pytest.raises(DemoscrubError, match="window must be odd"):
        TemporalOptions(window=2)


class Identity:
    """A stand-in policy whose prediction is the state itself."""

    def predict(self, states, filtered=True):
        return np.asarray(states)


def episodic(actions, predictions, episodes) -> DemoSet:
    names = ([f"s{i}" for i in range(4)], [f"a{i}" for i in range(4)])
    return DemoSet(predictions, actions, *names, episodes=episodes)


def smooth_errors(seed: int, n_episodes: int = 40, frames: int = 12):
    """Episodes whose recorded actions run a fraction of a frame off the motion the policy
    predicts (a policy's errors on a smooth movement lie along it): neighbouring frames err
    alike, and in the direction of the motion."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[None, :, None]
    phase, speed = rng.uniform(0, 6, (n_episodes, 1, 4)), rng.uniform(0.3, 0.6, (n_episodes, 1, 4))
    offset = rng.normal(0, 0.3, (n_episodes, 1, 1))
    predictions = np.sin(phase + speed * t).reshape(-1, 4)
    actions = np.sin(phase + speed * (t + offset)).reshape(-1, 4)
    actions = actions + rng.normal(0, 0.05, actions.shape)
    return actions, predictions, np.repeat(np.arange(n_episodes), frames)


def test_the_teacher_sets_the_zero_point_where_neighbouring_frames_err_alike():
    teacher = episodic(*smooth_errors(seed=3))
    shift = teacher_shift(Identity(), teacher)
    assert shift > 0
    # The teacher's own frames are then flagged at the rule's rate, 2.5 %.
    scores, _ = lag_scores(teacher.actions, teacher.states, teacher.episodes)
    assert (scores + shift < 0).mean() <= 0.025 < (scores < 0).mean()
    # A training set of the same kind, without lags, loses far fewer frames with the shift.
    train = episodic(*smooth_errors(seed=4))
    raw = temporal(Identity(), train, train.subset(np.arange(0)))
    shifted = temporal(Identity(), train, teacher)
    assert shifted.diagnostics["teacher_shift"] == shift
    np.testing.assert_allclose(shifted.score, raw.score + shift, rtol=0, atol=1e-12)
    assert (shifted.score < 0).mean() < 0.5 * (raw.score < 0).mean()


def test_where_the_normal_null_holds_the_teacher_moves_nothing_much():
    teacher = episodic(*moving_episodes(seed=5))  # independent noise from frame to frame
    scores, _ = lag_scores(teacher.actions, teacher.states, teacher.episodes)
    shift = teacher_shift(Identity(), teacher)
    assert shift == max(0.0, -np.quantile(scores, 0.025)) and shift < 0.5


def test_a_teacher_without_enough_frames_leaves_the_normal_null():
    actions, predictions, episodes = smooth_errors(seed=6)
    single = episodic(actions, predictions, np.arange(len(actions)))  # one frame an episode
    assert teacher_shift(Identity(), single) == 0.0
    few = episodic(actions[:36], predictions[:36], episodes[:36])  # 3 episodes, 36 frames
    assert teacher_shift(Identity(), few) == 0.0
