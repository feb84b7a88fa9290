"""The error-kind study's own measures: AUROC within equal episode lengths, the gap recovered."""

from __future__ import annotations

import numpy as np
import pytest

from demoscrub.experiments.error_kinds import length_controlled_auroc
from demoscrub.metrics import gap_recovered


def test_a_score_that_only_sees_episode_length_gets_one_half_once_length_is_controlled():
    # Long episodes hold most misleading rows; a score equal to the episode length ranks them first.
    episodes = np.repeat(np.arange(40), np.where(np.arange(40) < 20, 2, 8))
    lengths = np.where(np.repeat(np.arange(40), np.where(np.arange(40) < 20, 2, 8)) < 20, 2, 8)
    rng = np.random.default_rng(0)
    misleading = rng.random(len(episodes)) < np.where(lengths == 8, 0.4, 0.05)
    from sklearn.metrics import roc_auc_score

    assert roc_auc_score(misleading, lengths) > 0.55
    assert length_controlled_auroc(lengths.astype(float), misleading, episodes) == 0.5


def test_length_controlled_auroc_equals_auroc_when_every_episode_has_one_length():
    from sklearn.metrics import roc_auc_score

    rng = np.random.default_rng(1)
    episodes = np.repeat(np.arange(30), 5)
    misleading = rng.random(150) < 0.2
    score = misleading + rng.normal(size=150)
    assert length_controlled_auroc(score, misleading, episodes) == pytest.approx(
        roc_auc_score(misleading, score)
    )


def test_gap_recovered_is_the_share_of_the_distance_to_the_oracle():
    assert gap_recovered(50.0, 65.0, 70.0, 2.0) == pytest.approx(0.75)
    assert gap_recovered(50.0, 49.0, 51.0, 2.0) is None
    # An oracle worse than the corrupted set's policy leaves no gap: not a "125 % recovered".
    assert gap_recovered(45.8, 39.6, 40.8, 2.0) is None
    # Lower is better for an error: the gap is the oracle's reduction of it.
    assert gap_recovered(0.4, 0.25, 0.2, 1e-3, higher_is_better=False) == pytest.approx(0.75)
    assert gap_recovered(0.2, 0.25, 0.4, 1e-3, higher_is_better=False) is None
