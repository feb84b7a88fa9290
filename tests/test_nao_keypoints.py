import numpy as np
import pytest

from demoscrub.errors import DemoscrubError
from demoscrub.nao.keypoints import (
    STATE_NAMES,
    Keypoints,
    MissingJointsError,
    frame_order_key,
    to_state,
)

# Joints deliberately not in state order: the state must be assembled by name.
NAMES = ("RWrist", "Neck", "LShoulder", "RElbow", "LWrist", "RShoulder", "LElbow")
XY = {
    "RWrist": (10.0, 11.0),
    "Neck": (20.0, 21.0),
    "LShoulder": (30.0, 31.0),
    "RElbow": (40.0, 41.0),
    "LWrist": (50.0, 51.0),
    "RShoulder": (60.0, 61.0),
    "LElbow": (70.0, 71.0),
}


def _keypoints(confidence=None, xy=None, **kwargs):
    xy = xy or XY
    confidence = confidence or {}
    return Keypoints(
        np.array([xy[n] for n in NAMES]),
        np.array([confidence.get(n, 0.9) for n in NAMES]),
        NAMES,
        source="frame_7",
        **kwargs,
    )


def test_state_names_are_the_documented_twelve_columns_in_order():
    assert STATE_NAMES == (
        "state.LShoulder_x", "state.LShoulder_y", "state.RShoulder_x", "state.RShoulder_y",
        "state.LElbow_x", "state.LElbow_y", "state.RElbow_x", "state.RElbow_y",
        "state.LWrist_x", "state.LWrist_y", "state.RWrist_x", "state.RWrist_y",
    )


def test_state_takes_each_joint_by_name_in_state_order():
    state = to_state(_keypoints())
    expected = [v for name in STATE_NAMES for v in [XY[name[6:-2]][name.endswith("_y")]]]
    np.testing.assert_array_equal(state, expected)


def test_low_confidence_joint_is_reported_with_its_confidence_not_zeroed():
    with pytest.raises(MissingJointsError) as caught:
        to_state(_keypoints({"LWrist": 0.12, "RElbow": 0.29}))
    assert caught.value.joints == pytest.approx({"RElbow": 0.29, "LWrist": 0.12})
    message = str(caught.value)
    assert message.startswith("frame_7:")
    assert "LWrist (0.12)" in message and "RElbow (0.29)" in message
    assert isinstance(caught.value, DemoscrubError)


def test_confidence_equal_to_threshold_is_accepted():
    assert to_state(_keypoints({"LWrist": 0.3}), min_confidence=0.3).shape == (12,)


def test_joint_the_estimator_does_not_give_is_reported_as_not_estimated():
    names = tuple(n for n in NAMES if n != "RShoulder")
    kp = Keypoints(np.array([XY[n] for n in names]), np.ones(len(names)), names, source="f")
    with pytest.raises(MissingJointsError, match=r"RShoulder \(not estimated\)") as caught:
        to_state(kp)
    assert list(caught.value.joints) == ["RShoulder"]
    assert np.isnan(caught.value.joints["RShoulder"])


def test_non_finite_position_counts_as_missing_even_when_confident():
    xy = dict(XY, LElbow=(np.nan, np.nan))
    with pytest.raises(MissingJointsError) as caught:
        to_state(_keypoints(xy=xy))
    assert list(caught.value.joints) == ["LElbow"]


def test_frame_without_a_person_says_so():
    with pytest.raises(MissingJointsError, match="frame_7: no person detected"):
        to_state(_keypoints(people=0))


def test_mismatched_shapes_are_refused():
    with pytest.raises(DemoscrubError, match=r"xy \[2, 2\]"):
        Keypoints(np.zeros((3, 2)), np.zeros(2), ("LShoulder", "RShoulder"))


def test_frame_order_puts_numbers_in_numeric_order():
    names = ["f10.png", "f2.png", "f1.png", "g0.png", "f2b.png"]
    expected = ["f1.png", "f2.png", "f2b.png", "f10.png", "g0.png"]
    assert sorted(names, key=frame_order_key) == expected


@pytest.mark.parametrize("confidence", [np.nan, np.inf, -np.inf])
def test_a_non_finite_confidence_is_never_confident_enough(confidence):
    with pytest.raises(MissingJointsError) as caught:
        to_state(_keypoints({"LWrist": confidence}), min_confidence=0.0)
    assert str(caught.value) == (
        "frame_7: joints missing or below confidence 0: LWrist (not finite)")
    assert list(caught.value.joints) == ["LWrist"] and np.isnan(caught.value.joints["LWrist"])


@pytest.mark.parametrize("position", [(np.inf, 51.0), (50.0, -np.inf), (np.nan, 51.0)])
def test_a_non_finite_position_of_a_confident_joint_is_reported_as_not_finite(position):
    with pytest.raises(MissingJointsError, match=r"confidence 0.3: LWrist \(not finite\)$"):
        to_state(_keypoints(xy=dict(XY, LWrist=position)))


def test_each_unusable_joint_is_reported_with_its_own_reason():
    names = tuple(n for n in NAMES if n != "RShoulder")
    confidence = {"LWrist": np.nan, "RElbow": 0.1}
    kp = Keypoints(np.array([XY[n] for n in names]),
                   np.array([confidence.get(n, 0.9) for n in names]), names, source="f")
    with pytest.raises(MissingJointsError) as caught:
        to_state(kp)
    assert str(caught.value).endswith(
        "RShoulder (not estimated), RElbow (0.10), LWrist (not finite)")
