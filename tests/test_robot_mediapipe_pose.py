import sys

import numpy as np
import pytest

from demoscrub.errors import DemoscrubError
from demoscrub.nao.keypoints import MissingJointsError, to_state

# Where the astronaut's shoulder joints are in scikit-image's photo (512 x 512), read off the
# picture by eye: her right shoulder on the image's left, her left on the image's right.
NO_MEDIAPIPE = "MediaPipe not installed (pip install 'demoscrub[pose]')"
SHOULDERS_BY_EYE = {"RShoulder": (110.0, 245.0), "LShoulder": (325.0, 258.0)}
TOLERANCE_PX = 35.0


def test_missing_mediapipe_names_the_extra(monkeypatch):
    from demoscrub.robot.perception import mediapipe_pose

    monkeypatch.setitem(sys.modules, "mediapipe", None)
    with pytest.raises(DemoscrubError, match=r"pip install 'demoscrub\[pose\]'"):
        mediapipe_pose.MediaPipePose()


@pytest.fixture(scope="module")
def estimator():
    pytest.importorskip("mediapipe", reason=NO_MEDIAPIPE)
    from demoscrub.robot.perception.mediapipe_pose import MediaPipePose

    with MediaPipePose(static_image_mode=True) as pose:
        yield pose


@pytest.fixture(scope="module")
def astronaut(estimator):
    data = pytest.importorskip("skimage.data", reason="scikit-image not installed")
    return estimator.estimate(data.astronaut(), source="astronaut")


def test_shoulders_land_where_they_are_in_the_photo(astronaut):
    assert astronaut.people == 1 and astronaut.image_size == (512, 512)
    for name, expected in SHOULDERS_BY_EYE.items():
        xy, confidence = astronaut.joint(name)
        assert np.hypot(*(xy - expected)) < TOLERANCE_PX, (name, xy)
        assert confidence > 0.9


def test_hidden_left_wrist_is_reported_as_low_confidence(astronaut):
    _, confidence = astronaut.joint("LWrist")
    assert confidence < 0.3
    with pytest.raises(MissingJointsError) as caught:
        to_state(astronaut)
    assert "LWrist" in caught.value.joints
    assert "LShoulder" not in caught.value.joints and "RShoulder" not in caught.value.joints


def test_empty_scene_has_no_person(estimator):
    kp = estimator.estimate(np.full((240, 320, 3), 128, dtype=np.uint8), source="grey")
    assert kp.people == 0 and kp.image_size == (320, 240)
    assert (kp.confidence == 0).all()


def test_non_rgb_uint8_input_is_refused(estimator):
    with pytest.raises(DemoscrubError, match=r"expected an RGB uint8 image.*float64 \(4, 4, 3\)"):
        estimator.estimate(np.zeros((4, 4, 3)), source="f")


def test_closed_estimator_refuses_work():
    pytest.importorskip("mediapipe", reason=NO_MEDIAPIPE)
    from demoscrub.robot.perception.mediapipe_pose import MediaPipePose

    pose = MediaPipePose()
    pose.close()
    pose.close()
    with pytest.raises(DemoscrubError, match="closed"):
        pose.estimate(np.zeros((8, 8, 3), dtype=np.uint8))
