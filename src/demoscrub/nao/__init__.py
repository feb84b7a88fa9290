"""The Nao imitation task's model (pure functions, no I/O): the arm's joints, limits and forward
kinematics, and the performer's key joints the policy's state is built from. Driving a robot is
:mod:`demoscrub.robot`'s."""

from demoscrub.nao.kinematics import KEYPOINT_NAMES, forward_kinematics, inverse_kinematics
from demoscrub.nao.limits import (
    HARDWARE_LIMITS,
    JOINT_NAMES,
    PAPER_LIMITS,
    VELOCITY_LIMITS,
    clip_to,
)

__all__ = [
    "HARDWARE_LIMITS",
    "JOINT_NAMES",
    "KEYPOINT_NAMES",
    "PAPER_LIMITS",
    "VELOCITY_LIMITS",
    "clip_to",
    "forward_kinematics",
    "inverse_kinematics",
]
