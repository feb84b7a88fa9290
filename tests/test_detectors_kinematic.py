"""Kinematic consistency: key joints that some camera and body explain by the recorded angles
have no misfit; angles that belong to another pose do."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.kinematic import (
    MIN_TEACHER_ROWS,
    KinematicOptions,
    _jacobian_t,
    _project,
    kinematic,
    limb_directions,
    misfit,
    teacher_scale,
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
    teacher = DemoSet(exact_keypoints(poses, seed=8)
                      + np.random.default_rng(9).normal(0, 1.0, (60, 12)), poses.copy(),
                      list(STATE_NAMES), list(ACTION_NAMES))
    scores = kinematic(None, train, teacher).score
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
    jacobian = _jacobian_t(params, limbs).transpose(1, 2)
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


def heavy_tailed_rows(poses: np.ndarray, seed: int) -> DemoSet:
    """The poses' exact key joints with Student-t (3 degrees of freedom) detection noise: a tail
    heavier than the chi-square rule's."""
    noise = np.random.default_rng(seed).standard_t(3, (len(poses), 12))
    return DemoSet(exact_keypoints(poses, seed) + 2.0 * noise, poses.copy(), list(STATE_NAMES),
                   list(ACTION_NAMES))


@pytest.fixture(scope="module")
def many_poses():
    rng = np.random.default_rng(3)
    return sample_poses(sample_behaviours(400, rng), rng)


def test_the_teachers_tail_sets_the_tolerance_at_their_own_quantile(many_poses):
    teacher = heavy_tailed_rows(many_poses[:200], seed=4)
    train = heavy_tailed_rows(many_poses[200:], seed=5)
    widened = kinematic(None, train, teacher)
    rule = kinematic(None, train, teacher, KinematicOptions(outlier_rule="gaussian"))
    assert widened.diagnostics["tolerance_scale"] > 1.0
    assert rule.diagnostics["tolerance_scale"] == 1.0
    ours, theirs = misfit(train.states, train.actions) ** 2, misfit(
        teacher.states, teacher.actions) ** 2
    expected = np.median(ours) * np.quantile(theirs, 0.975) / np.median(theirs)
    assert widened.diagnostics["tolerance"] == pytest.approx(expected, rel=1e-9)
    assert (widened.score < 0).sum() < (rule.score < 0).sum()
    # The teacher judged against itself: no more than its own 2.5 % tail is flagged.
    own = kinematic(None, teacher, teacher).score
    assert 0 < (own < 0).sum() <= np.ceil(0.025 * len(teacher))


def test_too_few_teacher_rows_keep_the_rule(many_poses):
    teacher = heavy_tailed_rows(many_poses[: MIN_TEACHER_ROWS - 1], seed=4)
    train = heavy_tailed_rows(many_poses[200:], seed=5)
    assert teacher_scale(teacher) == 1.0
    assert kinematic(None, train, teacher).diagnostics["tolerance_scale"] == 1.0


def test_an_unknown_outlier_rule_is_refused():
    with pytest.raises(DemoscrubError, match="unknown outlier rule 'median'"):
        KinematicOptions(outlier_rule="median")


def test_auto_can_widen_the_kinematic_tolerance_by_every_reference_rows_misfits(many_poses):
    from dataclasses import replace

    from demoscrub.detectors.kinematic import scores_of_misfit
    from demoscrub.detectors.select import AutoOptions, candidate_scores, split_reference
    from demoscrub.pipeline import fit_policy

    teacher = heavy_tailed_rows(many_poses[:200], seed=4)
    train = heavy_tailed_rows(many_poses[200:], seed=5)
    policy, _ = fit_policy(train, "linear")
    anchor, validation = split_reference(teacher, 0.5, seed=0)
    options = AutoOptions(candidates=("cv-residual", "kinematic", "kinematic+cv"))
    assert options.kinematic_rule == "gaussian"  # measured, not taken: docs/detectors.md
    taught = candidate_scores(policy, train, anchor, replace(options, kinematic_rule="teacher"),
                              0, True, validation)
    rule = candidate_scores(policy, train, anchor, options, 0, True, validation)
    scale = teacher_scale(teacher)
    assert scale > 1.0 and taught.kinematic_scale == pytest.approx(scale, rel=1e-12)
    assert rule.kinematic_scale == 1.0
    squared = misfit(train.states, train.actions) ** 2
    np.testing.assert_allclose(taught["kinematic"], scores_of_misfit(squared, scale)[0],
                               rtol=1e-12)
    np.testing.assert_allclose(rule["kinematic"], scores_of_misfit(squared)[0], rtol=1e-12)
    # The residual share is the teacher's tail's alone: the widening moves only the kinematic part.
    np.testing.assert_array_equal(taught["cv-residual"], rule["cv-residual"])
    assert (taught["kinematic+cv"] < 0).sum() < (rule["kinematic+cv"] < 0).sum()


def test_auto_refuses_an_unknown_rule_naming_which():
    from demoscrub.detectors.select import AutoOptions

    for field, kind in (("lag_rule", "lag"), ("kinematic_rule", "kinematic")):
        with pytest.raises(DemoscrubError, match=f"unknown {kind} rule 'median'"):
            AutoOptions(**{field: "median"})
