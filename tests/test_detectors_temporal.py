"""The lag detector: a frame recording another frame's action is flagged, with its shift."""

from __future__ import annotations

import numpy as np
import pytest

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.temporal import (
    MAX_SHIFT,
    TemporalOptions,
    lag_scores,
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
