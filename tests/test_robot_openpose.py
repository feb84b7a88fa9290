import json
import math
from pathlib import Path

import numpy as np
import pytest

from demoscrub.errors import DemoscrubError
from demoscrub.nao.keypoints import MissingJointsError, to_state
from demoscrub.robot.perception.openpose import (
    parse_openpose,
    read_openpose_file,
    read_openpose_folder,
)

DATA = Path(__file__).parent / "data" / "openpose"
BODY25 = DATA / "body25"
COCO18 = DATA / "coco18"


def _joint(kp, name):
    xy, confidence = kp.joint(name)
    return (*xy.tolist(), confidence)


def test_body25_joints_come_from_their_indices():
    kp = read_openpose_file(BODY25 / "video_000000000000_keypoints.json")
    # Values as written in the file at BODY_25 indices 1, 2, 4, 5, 7, 9 and 12.
    assert _joint(kp, "Neck") == (320.1, 171.6, 0.91)
    assert _joint(kp, "RShoulder") == (262.3, 173.0, 0.88)
    assert _joint(kp, "RWrist") == (151.2, 148.9, 0.81)
    assert _joint(kp, "LShoulder") == (381.2, 170.4, 0.89)
    assert _joint(kp, "LWrist") == (418.5, 318.7, 0.79)
    assert _joint(kp, "RHip") == (290.4, 332.8, 0.74)
    assert _joint(kp, "LHip") == (347.6, 330.2, 0.75)
    assert kp.source == "video_000000000000" and kp.people == 1


def test_coco18_hips_come_from_indices_8_and_11():
    kp = read_openpose_file(COCO18 / "clip_000000000000_keypoints.json")
    assert _joint(kp, "RHip") == (288.1, 335.4, 0.73)
    assert _joint(kp, "LHip") == (346.0, 334.0, 0.74)
    assert _joint(kp, "LElbow") == (390.2, 256.7, 0.84)


def test_undetected_joint_has_zero_confidence_and_no_position():
    kp = read_openpose_file(BODY25 / "video_000000000001_keypoints.json")
    xy, confidence = kp.joint("LWrist")
    assert confidence == 0.0 and np.isnan(xy).all()
    with pytest.raises(MissingJointsError) as caught:
        to_state(kp)
    assert caught.value.joints == {"LWrist": 0.0}


def test_empty_people_is_a_frame_without_a_person():
    kp = read_openpose_file(BODY25 / "video_000000000002_keypoints.json")
    assert kp.people == 0
    with pytest.raises(MissingJointsError, match="video_000000000002: no person detected"):
        to_state(kp)


def test_of_several_people_the_most_confident_is_kept_whatever_its_place():
    kp = read_openpose_file(COCO18 / "clip_000000000001_keypoints.json")
    alone = read_openpose_file(COCO18 / "clip_000000000000_keypoints.json")
    assert kp.people == 2
    np.testing.assert_array_equal(kp.xy, alone.xy)


def test_folder_is_read_in_frame_order():
    labels = [kp.source for kp in read_openpose_folder(BODY25)]
    assert labels == ["video_000000000000", "video_000000000001", "video_000000000002"]


def test_unpadded_frame_numbers_are_ordered_numerically(tmp_path):
    document = json.loads((BODY25 / "video_000000000000_keypoints.json").read_text())
    for n in (10, 2, 1):
        (tmp_path / f"take_{n}_keypoints.json").write_text(json.dumps(document))
    assert [kp.source for kp in read_openpose_folder(tmp_path)] == ["take_1", "take_2", "take_10"]


def test_malformed_json_names_the_file(tmp_path):
    path = tmp_path / "x_000000000000_keypoints.json"
    path.write_text('{"version":1.3,"people":[{"pose_keypoints_2d":[1,2')
    with pytest.raises(DemoscrubError, match=r"x_000000000000_keypoints\.json: malformed JSON"):
        read_openpose_file(path)


@pytest.mark.parametrize(
    ("document", "message"),
    [
        ({"version": 1.3}, "no 'people' list"),
        ([1, 2, 3], "no 'people' list"),
        ({"people": [{"person_id": [-1]}]}, "person 0 has no 'pose_keypoints_2d'"),
        ({"people": [{"pose_keypoints_2d": [1.0] * 45}]}, "has 45 numbers"),
        ({"people": [{"pose_keypoints_2d": ["a"] * 54}]}, "non-numbers"),
        ({"people": [{"pose_keypoints_2d": 5.0}]}, "has 1 numbers"),
    ],
)
def test_documents_that_are_not_openpose_output_are_refused(document, message):
    with pytest.raises(DemoscrubError, match=message) as caught:
        parse_openpose(document, source="frame.json")
    assert str(caught.value).startswith("frame.json")


def test_folder_without_openpose_files_is_refused(tmp_path):
    with pytest.raises(DemoscrubError, match="no OpenPose files"):
        read_openpose_folder(tmp_path)


def _body25(edits: dict[int, object]) -> dict:
    """Frame 0 of the BODY_25 sample with ``pose_keypoints_2d[i] = value`` for each edit."""
    document = json.loads((BODY25 / "video_000000000000_keypoints.json").read_text())
    for i, value in edits.items():
        document["people"][0]["pose_keypoints_2d"][i] = value
    return document


def _same(a, b) -> bool:
    return np.array_equal(a.xy, b.xy, equal_nan=True) and np.array_equal(
        a.confidence, b.confidence, equal_nan=True)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, None])
def test_a_non_finite_number_in_a_joint_not_read_changes_nothing(value):
    clean = parse_openpose(_body25({}), source="f")
    # Right knee x (BODY_25 10), left ankle confidence (14), right eye y (15).
    edited = parse_openpose(_body25({30: value, 44: value, 46: value}), source="f")
    assert _same(edited, clean)
    np.testing.assert_array_equal(to_state(edited), to_state(clean))


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, None])
def test_a_non_finite_number_in_an_arm_joint_makes_that_joint_unusable_and_says_so(value):
    # Left wrist (BODY_25 7) confidence, right elbow (3) x.
    kp = parse_openpose(_body25({23: value, 9: value}), source="f")
    for name in ("LWrist", "RElbow"):
        xy, confidence = kp.joint(name)
        assert np.isnan(xy).all() and math.isnan(confidence)
    assert kp.joint("LShoulder")[1] == 0.89
    with pytest.raises(MissingJointsError) as caught:
        to_state(kp)
    assert str(caught.value) == (
        "f: joints missing or below confidence 0.3: RElbow (not finite), LWrist (not finite)")


def test_a_non_finite_torso_joint_leaves_the_arm_state_alone():
    kp = parse_openpose(_body25({3: math.nan, 3 * 9 + 2: math.inf}), source="f")
    assert math.isnan(kp.joint("Neck")[1]) and math.isnan(kp.joint("RHip")[1])
    np.testing.assert_array_equal(to_state(kp), to_state(parse_openpose(_body25({}))))


def test_openposes_cxx_spelling_of_nan_and_infinity_is_read(tmp_path):
    path = tmp_path / "cxx_000000000000_keypoints.json"
    text = json.dumps(_body25({30: 1e300, 31: -1e300, 32: 2e300, 23: 3e300}))
    # OpenPose writes floats with C++ streams: nan, -nan (glibc), inf, -inf, which JSON lacks.
    for number, word in (("-1e+300", "-inf"), ("1e+300", "inf"), ("2e+300", "-nan"),
                         ("3e+300", "nan")):
        text = text.replace(number, word)
    path.write_text(text)
    kp = read_openpose_file(path)
    assert _same(kp, parse_openpose(_body25({30: math.inf, 31: -math.inf, 32: math.nan,
                                             23: math.nan}), source="x"))
    assert math.isnan(kp.joint("LWrist")[1])


def test_malformed_json_with_a_bare_nan_is_still_malformed(tmp_path):
    path = tmp_path / "x_000000000000_keypoints.json"
    path.write_text('{"version":1.3,"people":[{"pose_keypoints_2d":[nan, 2')
    with pytest.raises(DemoscrubError, match="malformed JSON"):
        read_openpose_file(path)


def test_a_nan_does_not_hand_the_frame_to_a_less_confident_person():
    document = json.loads((COCO18 / "clip_000000000001_keypoints.json").read_text())
    # The second person is the confident one (summed confidence 7.4 against 3.3).
    document["people"][1]["pose_keypoints_2d"][3 * 7 + 2] = math.nan
    kp = parse_openpose(document, source="crowd")
    alone = read_openpose_file(COCO18 / "clip_000000000000_keypoints.json")
    assert math.isnan(kp.joint("LWrist")[1])
    for name in set(kp.names) - {"LWrist"}:
        np.testing.assert_array_equal(kp.joint(name)[0], alone.joint(name)[0])
