"""Key joints from RGB images with MediaPipe's BlazePose (the optional extra ``demoscrub[pose]``).

MediaPipe 0.10.14 ships the ``pose_landmark_full`` model, so it runs offline on a CPU; only model
complexity 1 is bundled (0 and 2 would be downloaded at first use), hence it is fixed here.
"""

from __future__ import annotations

import warnings

import numpy as np

from demoscrub.errors import DemoscrubError
from demoscrub.nao.keypoints import Keypoints

#: BlazePose landmark index of each joint demoscrub uses (the performer's own left and right).
LANDMARKS: dict[str, int] = {
    "LShoulder": 11,
    "RShoulder": 12,
    "LElbow": 13,
    "RElbow": 14,
    "LWrist": 15,
    "RWrist": 16,
    "LHip": 23,
    "RHip": 24,
}

JOINTS: tuple[str, ...] = tuple(LANDMARKS)


def _pose_module():
    try:
        import mediapipe
    except ImportError as exc:
        raise DemoscrubError(
            "pose estimation needs MediaPipe: pip install 'demoscrub[pose]'"
        ) from exc
    return mediapipe.solutions.pose


def _check_image(image: object, source: str) -> np.ndarray:
    """``image`` as a contiguous RGB uint8 array [H, W, 3]; anything else is refused."""
    array = np.asarray(image)
    if array.dtype != np.uint8 or array.ndim != 3 or array.shape[2] != 3:
        raise DemoscrubError(
            f"{source}: expected an RGB uint8 image [H, W, 3], got {array.dtype} {array.shape}"
        )
    return np.ascontiguousarray(array)


class MediaPipePose:
    """A BlazePose estimator built once and reused for every frame; close it when done.

    Parameters
    ----------
    static_image_mode
        True treats every image on its own (photos, folders); False tracks the person from frame to
        frame (video, webcam), which is faster and steadier.
    min_detection_confidence
        Below this the detector reports no person.
    """

    def __init__(self, static_image_mode: bool = True, min_detection_confidence: float = 0.5):
        self.static_image_mode = static_image_mode
        self.min_detection_confidence = min_detection_confidence
        self._graph = _pose_module().Pose(
            static_image_mode=static_image_mode,
            model_complexity=1,
            min_detection_confidence=min_detection_confidence,
        )

    def estimate(self, image: np.ndarray, source: str = "<memory>") -> Keypoints:
        """Keypoints in pixels of the person in ``image`` (RGB uint8); visibility is confidence.

        When no person is found the result has ``people == 0`` and zero confidence everywhere.
        """
        if self._graph is None:
            raise DemoscrubError(f"{source}: the MediaPipe estimator was closed")
        image = _check_image(image, source)
        height, width = image.shape[:2]
        with warnings.catch_warnings():
            # MediaPipe's own protobuf calls warn of a deprecation nobody using it can act on.
            warnings.filterwarnings("ignore", "SymbolDatabase.GetPrototype", UserWarning)
            result = self._graph.process(image)
        if result.pose_landmarks is None:
            return Keypoints(
                np.full((len(JOINTS), 2), np.nan), np.zeros(len(JOINTS)), JOINTS,
                image_size=(width, height), source=source, people=0,
            )
        landmarks = result.pose_landmarks.landmark
        picked = [landmarks[LANDMARKS[name]] for name in JOINTS]
        xy = np.array([[lm.x * width, lm.y * height] for lm in picked])
        confidence = np.clip([lm.visibility for lm in picked], 0.0, 1.0)
        return Keypoints(xy, confidence, JOINTS, image_size=(width, height), source=source)

    def close(self) -> None:
        """Release the MediaPipe graph; later ``estimate`` calls raise."""
        if self._graph is not None:
            self._graph.close()
            self._graph = None

    def __enter__(self) -> MediaPipePose:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
