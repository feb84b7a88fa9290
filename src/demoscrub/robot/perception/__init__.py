"""Perception: the performer's key joints from images, video, a webcam (MediaPipe) or OpenPose JSON.

Flow: :func:`~demoscrub.robot.perception.sources.open_source` -> frames -> Keypoints (MediaPipe,
or read from OpenPose JSON) -> :func:`~demoscrub.nao.keypoints.to_state`, the policy's input.
MediaPipe and OpenCV are imported only when images are read or estimated (``demoscrub[pose]``).
"""

from demoscrub.nao.keypoints import (
    ARM_JOINTS,
    STATE_NAMES,
    TORSO_JOINTS,
    Keypoints,
    MissingJointsError,
    to_state,
)
from demoscrub.robot.perception.openpose import (
    parse_openpose,
    read_openpose_file,
    read_openpose_folder,
)
from demoscrub.robot.perception.sources import FrameSource, open_source

__all__ = [
    "ARM_JOINTS",
    "STATE_NAMES",
    "TORSO_JOINTS",
    "FrameSource",
    "Keypoints",
    "MissingJointsError",
    "open_source",
    "parse_openpose",
    "read_openpose_file",
    "read_openpose_folder",
    "to_state",
]
