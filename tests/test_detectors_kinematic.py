"""Kinematic consistency: key joints that some camera and body explain by the recorded angles
have no misfit; angles that belong to another pose do."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.kinematic import (
    _jacobian,
    _project,
    kinematic,
    limb_directions,
    misfit,
)
from demoscrub.errors import DemoscrubError
from demoscrub.experiments.behaviours import sample_behaviours, sample_poses
from demoscrub.policies.nao_imitation import ACTION_NAMES, STATE_NAMES


def exact_keypoints(angles: np.ndarray, seed: int = 0) -> np.ndarray:
    """Key joints projected by the model itself: random camera turns, positions and bodies."""
    rng = np.random.default_rng(seed)
    limbs = torch.as_tensor(limb_directions(angles))
    rows = []
    for limb in limbs:
        params = torch.tensor([
            *rng.normal(0, 0.15, 3), *rng.uniform(200, 400, 2),
            np.log(rng.uniform(60, 90)), np.log(rng.uniform(90, 130)), np.log(rng.uniform(80, 110)),
        ], dtype=torch.float64)
        rows.append(_project(params[None], limb[None])[0].numpy())
    return np.array(rows)


@pytest.fixture(scope="module")
def poses():
    rng = np.random.default_rng(1)
    return sample_poses(sample_behaviours(60, rng), rng)


def test_key_joints_the_model_explains_have_no_misfit(poses):
    assert misfit(exact_keypoints(poses), poses).max() < 1e-6


def test_angles_of_another_pose_leave_a_misfit(poses):
    states = exact_keypoints(poses)
    others = np.roll(poses, 1, axis=0)
    far = np.linalg.norm(others - poses, axis=1) > 1.0
    assert far.sum() > 20
    assert np.median(misfit(states[far], others[far])) > 0.05


def test_the_detector_scores_the_wrong_rows_lowest(poses):
    states = exact_keypoints(poses) + np.random.default_rng(2).normal(0, 1.0, (60, 12))
    actions = poses.copy()
    actions[:5] = np.roll(poses, 7, axis=0)[:5]
    train = DemoSet(states, actions, list(STATE_NAMES), list(ACTION_NAMES))
    scores = kinematic(None, train, train).score
    assert set(np.argsort(scores)[:5]) == set(range(5))
    assert (scores[:5] < 0).all() and np.mean(scores[5:] > 0) > 0.9


def test_another_layout_is_refused_naming_the_one_needed():
    train = DemoSet(np.zeros((4, 2)), np.zeros((4, 1)))
    with pytest.raises(DemoscrubError, match="Nao imitation layout"):
        kinematic(None, train, train)


def test_the_closed_form_jacobian_is_the_projections_derivative():
    # Levenberg-Marquardt steps on the closed form; autograd of the projection, row by row, is
    # the reference it must equal.
    rng = np.random.default_rng(3)
    angles = sample_poses(sample_behaviours(5, rng), rng)[:5]
    limbs = torch.as_tensor(limb_directions(angles))
    params = torch.as_tensor(np.column_stack([
        rng.normal(0, 0.6, (5, 3)), rng.uniform(200, 400, (5, 2)), rng.normal(4.5, 0.2, (5, 3)),
    ]))
    params[0, :3] = 0.0  # the fit's first start: no turn at all
    jacobian = _jacobian(params, limbs)
    for n in range(5):
        expected = torch.autograd.functional.jacobian(
            lambda p, n=n: _project(p[None], limbs[n : n + 1])[0], params[n]
        )
        torch.testing.assert_close(jacobian[n], expected, rtol=1e-10, atol=1e-8)


def test_the_rotations_derivative_by_hand_is_forward_mode_autodiffs():
    from torch.func import jvp

    from demoscrub.detectors.kinematic import _rotation_t, _rotation_t_derivatives

    generator = torch.Generator().manual_seed(0)
    for scale in (3.0, 1.0, 1e-3, 1e-9, 0.0):  # down to the zero rotation the fits start from
        axis = scale * torch.randn(200, 3, dtype=torch.float64, generator=generator)
        got = _rotation_t_derivatives(axis)
        for j in range(3):
            direction = torch.zeros_like(axis)
            direction[:, j] = 1.0
            want = jvp(_rotation_t, (axis,), (direction,))[1]
            torch.testing.assert_close(got[j], want, rtol=1e-12, atol=1e-14)
