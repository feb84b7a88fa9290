"""The safety layer: every sent pose is inside the hardware limits and within max_delta of the last
one; non-finite outputs are never sent."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from demoscrub.errors import DemoscrubError
from demoscrub.nao.limits import HARDWARE_LIMITS, JOINT_NAMES, PAPER_LIMITS
from demoscrub.robot.safety import check_max_delta, check_speed, hold, make_safe

MIDDLE = HARDWARE_LIMITS.mean(axis=1)

poses = arrays(float, 8, elements=st.floats(-4.0, 4.0))


@settings(max_examples=200, deadline=None)
@given(proposed=poses, last=poses, max_delta=st.floats(0.01, 2.0))
def test_a_sent_pose_is_inside_the_limits_and_near_the_last_safe_pose(proposed, last, max_delta):
    last = np.clip(last, HARDWARE_LIMITS[:, 0], HARDWARE_LIMITS[:, 1])
    decision = make_safe(proposed, last, max_delta)
    assert decision.send
    assert np.all(decision.angles >= HARDWARE_LIMITS[:, 0] - 1e-12)
    assert np.all(decision.angles <= HARDWARE_LIMITS[:, 1] + 1e-12)
    assert np.max(np.abs(decision.angles - last)) <= max_delta + 1e-12


def test_a_safe_proposal_goes_out_unchanged_without_reasons():
    proposed = MIDDLE + 0.1
    decision = make_safe(proposed, MIDDLE, max_delta=0.3)
    assert decision.send and decision.reasons == ()
    np.testing.assert_array_equal(decision.angles, proposed)


def test_a_non_finite_output_holds_the_last_safe_pose_and_names_the_joints():
    proposed = MIDDLE.copy()
    proposed[[1, 6]] = [np.nan, np.inf]
    decision = make_safe(proposed, MIDDLE, max_delta=0.3)
    assert not decision.send
    np.testing.assert_array_equal(decision.angles, MIDDLE)
    assert decision.reasons == ("non-finite output for LShoulderRoll, RElbowYaw",)


def test_the_paper_filter_range_is_clipped_to_the_hardware_limits():
    # The limiting filter lets LShoulderRoll reach 1.658; the robot stops at 1.3265.
    reachable = np.clip(PAPER_LIMITS[:, 1], HARDWARE_LIMITS[:, 0], HARDWARE_LIMITS[:, 1])
    decision = make_safe(PAPER_LIMITS[:, 1], reachable, max_delta=0.3)
    np.testing.assert_array_equal(decision.angles, reachable)
    assert decision.reasons == (
        "clipped to the hardware limits: LShoulderPitch, LShoulderRoll, LElbowYaw, LElbowRoll, "
        "RShoulderPitch, RElbowYaw, RElbowRoll",
    )


def test_a_jump_is_cut_to_max_delta_in_the_direction_of_the_proposal():
    proposed = MIDDLE.copy()
    proposed[0] += 1.0
    proposed[4] -= 1.0
    decision = make_safe(proposed, MIDDLE, max_delta=0.25)
    expected = MIDDLE.copy()
    expected[0] += 0.25
    expected[4] -= 0.25
    np.testing.assert_allclose(decision.angles, expected)
    assert decision.reasons == ("change capped at 0.25 rad: LShoulderPitch, RShoulderPitch",)


def test_hold_keeps_a_copy_of_the_pose_and_the_reason():
    pose = MIDDLE.copy()
    decision = hold(pose, "no person")
    pose[0] = 9.0
    assert not decision.send and decision.reasons == ("no person",)
    np.testing.assert_array_equal(decision.angles, MIDDLE)
    assert len(decision.angles) == len(JOINT_NAMES)


@pytest.mark.parametrize("fraction", [0.0, -0.1, 1.5, float("nan")])
def test_speed_fractions_outside_zero_to_one_are_refused(fraction):
    with pytest.raises(DemoscrubError, match="--speed"):
        check_speed(fraction)


def test_speed_one_is_full_speed_and_allowed():
    assert check_speed(1.0) == 1.0


@pytest.mark.parametrize("max_delta", [0.0, -0.3, float("nan"), float("inf")])
def test_max_delta_must_be_a_positive_finite_angle(max_delta):
    with pytest.raises(DemoscrubError, match="--max-delta"):
        check_max_delta(max_delta)
