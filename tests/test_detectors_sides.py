"""Confused sides: a row whose key joints or angles have left and right exchanged fits the
kinematics once they are exchanged back; a correct row with an asymmetric pose fits worse."""

from __future__ import annotations

import numpy as np
import pytest
from test_detectors_kinematic import exact_keypoints

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.sides import side_ratios, side_tolerance, sides
from demoscrub.errors import DemoscrubError
from demoscrub.experiments.behaviours import sample_behaviours, sample_poses
from demoscrub.nao.keypoints import swap_sides
from demoscrub.nao.kinematics import mirror_angles
from demoscrub.policies.nao_imitation import ACTION_NAMES, STATE_NAMES


@pytest.fixture(scope="module")
def poses():
    rng = np.random.default_rng(11)
    return sample_poses(sample_behaviours(160, rng), rng)


def nao_set(states, actions) -> DemoSet:
    return DemoSet(states, actions, list(STATE_NAMES), list(ACTION_NAMES))


def asymmetric(poses: np.ndarray) -> np.ndarray:
    """Rows whose arms are far from each other's mirror image."""
    return np.linalg.norm(mirror_angles(poses) - poses, axis=1) > 0.8


def test_exchanging_sides_twice_changes_nothing_and_pairs_each_joint_with_its_twin(poses):
    states = exact_keypoints(poses)
    np.testing.assert_array_equal(swap_sides(swap_sides(states)), states)
    np.testing.assert_array_equal(mirror_angles(mirror_angles(poses)), poses)
    twins = states.reshape(-1, 6, 2)[:, [1, 0, 3, 2, 5, 4]].reshape(states.shape)
    np.testing.assert_array_equal(swap_sides(states), twins)
    signs = np.array([1.0, -1.0, -1.0, -1.0])
    np.testing.assert_array_equal(mirror_angles(poses), np.concatenate(
        [poses[:, 4:] * signs, poses[:, :4] * signs], axis=1))


def test_swapped_key_joints_and_mirrored_angles_fit_once_exchanged_back(poses):
    far = asymmetric(poses)
    assert far.sum() > 40
    states = exact_keypoints(poses)
    correct = side_ratios(states[far], poses[far])
    swapped = side_ratios(swap_sides(states[far]), poses[far])
    mirrored = side_ratios(states[far], mirror_angles(poses[far]))
    assert np.median(correct) < 0
    # Exchanged back, the model explains the row exactly: its misfit falls by orders of magnitude.
    assert (swapped > 5).all() and (mirrored > 5).all()


def test_the_tolerance_is_the_teachers_own_quantile_and_never_below_zero(poses):
    rng = np.random.default_rng(12)
    noisy = exact_keypoints(poses, seed=3) + rng.normal(0, 2.0, (len(poses), 12))
    teacher = nao_set(noisy, poses.copy())
    own = sides(None, teacher, teacher)
    ratios = side_ratios(teacher.states, teacher.actions)
    assert own.diagnostics["tolerance"] == max(0.0, np.quantile(ratios, 0.975))
    assert (own.score < 0).sum() <= np.ceil(0.025 * len(teacher))
    assert side_tolerance(np.array([-3.0, -2.0, -1.0])) == 0.0
    assert side_tolerance(np.zeros(0)) == 0.0


def test_the_detector_ranks_the_confused_rows_first(poses):
    rng = np.random.default_rng(13)
    far = np.flatnonzero(asymmetric(poses))
    states = exact_keypoints(poses, seed=5) + rng.normal(0, 1.0, (len(poses), 12))
    actions = poses.copy()
    states[far[:6]] = swap_sides(states[far[:6]])
    actions[far[6:12]] = mirror_angles(actions[far[6:12]])
    teacher = nao_set(exact_keypoints(poses, seed=6) + rng.normal(0, 1.0, (len(poses), 12)),
                      poses.copy())
    scores = sides(None, nao_set(states, actions), teacher).score
    assert set(np.argsort(scores)[:12]) == set(far[:12])
    assert (scores[far[:12]] < 0).all()
    # No row scores above the tolerance: fitting worse with the sides exchanged proves nothing.
    tolerance = sides(None, nao_set(states, actions), teacher).diagnostics["tolerance"]
    assert scores.max() <= tolerance and np.isclose(scores, tolerance).mean() > 0.5


def test_another_layout_is_refused_naming_the_one_needed():
    train = DemoSet(np.zeros((4, 2)), np.zeros((4, 1)))
    with pytest.raises(DemoscrubError, match="--detector sides needs the Nao imitation layout"):
        sides(None, train, train)


def test_autos_sides_candidate_is_the_detector_on_the_whole_reference(poses):
    from demoscrub.detectors.select import AutoOptions, candidate_scores, split_reference
    from demoscrub.pipeline import fit_policy

    rng = np.random.default_rng(14)
    train = nao_set(exact_keypoints(poses[:100], seed=7) + rng.normal(0, 1.0, (100, 12)),
                    poses[:100].copy())
    train.states[:5] = swap_sides(train.states[:5])
    reference = nao_set(exact_keypoints(poses[100:], seed=8) + rng.normal(0, 1.0, (60, 12)),
                        poses[100:].copy())
    policy, _ = fit_policy(train, "linear")
    anchor, validation = split_reference(reference, 0.5, seed=0)
    options = AutoOptions(candidates=("cv-residual", "sides", "sides+cv"))
    scores = candidate_scores(policy, train, anchor, options, 0, True, validation)
    alone = sides(None, train, reference)
    np.testing.assert_allclose(scores["sides"], alone.score, rtol=1e-12, atol=1e-12)
    # Either beyond its tolerance flags the row.
    flagged = scores["sides+cv"] < 0
    np.testing.assert_array_equal(flagged, (alone.score < 0) | (scores["cv-residual"] < 0))
    assert flagged[:5][asymmetric(poses[:5])].all()
    assert {"sides", "sides+cv"} <= set(AutoOptions().candidates)  # defaults since session 16
