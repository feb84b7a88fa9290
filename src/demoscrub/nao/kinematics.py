"""Forward and inverse kinematics of the Nao's two arms (pure, vectorised numpy).

Frame: the torso, in millimetres, x forward, y to the robot's left, z up. All-zero angles hold both
arms straight forward. Each arm's chain applies an offset, then its joint's rotation:

    torso -> (0, +-SHOULDER_OFFSET_Y, SHOULDER_OFFSET_Z) -> ShoulderPitch (about y)
          -> ShoulderRoll (about z) -> (UPPER_ARM_LENGTH, +-ELBOW_OFFSET_Y, 0)
          -> ElbowYaw (about x) -> ElbowRoll (about z) -> (LOWER_ARM_LENGTH, 0, 0) = wrist
          -> (HAND_OFFSET_X, 0, -HAND_OFFSET_Z) = hand (WristYaw held at 0)

with + for the left arm and - for the right. The same chain with other lengths
(:class:`ArmGeometry`) places a human performer's joints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from demoscrub.errors import DemoscrubError
from demoscrub.nao.limits import JOINT_NAMES

SHOULDER_OFFSET_Y = 98.0
SHOULDER_OFFSET_Z = 100.0
UPPER_ARM_LENGTH = 105.0
ELBOW_OFFSET_Y = 15.0
LOWER_ARM_LENGTH = 55.95
HAND_OFFSET_X = 57.75
HAND_OFFSET_Z = 12.31

#: Rows of :func:`forward_kinematics`'s output; ``LHand`` and ``RHand`` follow when asked for.
KEYPOINT_NAMES: tuple[str, ...] = ("LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist")
HAND_NAMES: tuple[str, ...] = ("LHand", "RHand")

#: Below this forearm-to-upper-arm sine the elbow counts as straight and ElbowYaw is reported as 0.
STRAIGHT_ELBOW_SINE = 1e-9


@dataclass(frozen=True)
class ArmGeometry:
    """Link offsets of a two-armed chain (mm); each field a float or an array broadcasting to the
    batch shape of the angles, so every sample may have its own body."""

    shoulder_offset_y: float | np.ndarray = SHOULDER_OFFSET_Y
    shoulder_offset_z: float | np.ndarray = SHOULDER_OFFSET_Z
    upper_arm_length: float | np.ndarray = UPPER_ARM_LENGTH
    elbow_offset_y: float | np.ndarray = ELBOW_OFFSET_Y
    lower_arm_length: float | np.ndarray = LOWER_ARM_LENGTH
    hand_offset_x: float | np.ndarray = HAND_OFFSET_X
    hand_offset_z: float | np.ndarray = HAND_OFFSET_Z


NAO_ARMS = ArmGeometry()


#: Sign changes that turn one arm's angles (pitch, roll, yaw, elbow roll) into the other arm's
#: mirror image.
MIRROR_SIGNS = np.array([1.0, -1.0, -1.0, -1.0])


def mirror_angles(angles: np.ndarray) -> np.ndarray:
    """8-angle poses ``[..., 8]`` of the mirror image of ``angles``: the arms exchanged, each
    mirrored (pitch kept, rolls and yaw negated)."""
    angles = np.asarray(angles)
    return np.concatenate([angles[..., 4:] * MIRROR_SIGNS, angles[..., :4] * MIRROR_SIGNS],
                          axis=-1)


def rotation_x(angle: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` about x by ``angle`` ``[...]``."""
    c, s, one, zero = np.cos(angle), np.sin(angle), np.ones_like(angle), np.zeros_like(angle)
    return np.stack([one, zero, zero, zero, c, -s, zero, s, c], axis=-1).reshape(*c.shape, 3, 3)


def rotation_y(angle: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` about y by ``angle`` ``[...]``."""
    c, s, one, zero = np.cos(angle), np.sin(angle), np.ones_like(angle), np.zeros_like(angle)
    return np.stack([c, zero, s, zero, one, zero, -s, zero, c], axis=-1).reshape(*c.shape, 3, 3)


def rotation_z(angle: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` about z by ``angle`` ``[...]``."""
    c, s, one, zero = np.cos(angle), np.sin(angle), np.ones_like(angle), np.zeros_like(angle)
    return np.stack([c, -s, zero, s, c, zero, zero, zero, one], axis=-1).reshape(*c.shape, 3, 3)


def _vector(shape: tuple[int, ...], x, y, z) -> np.ndarray:
    return np.stack([np.broadcast_to(np.asarray(v, dtype=np.float64), shape) for v in (x, y, z)],
                    axis=-1)


def _apply(rotation: np.ndarray, vector: np.ndarray) -> np.ndarray:
    return np.einsum("...ij,...j->...i", rotation, vector)


def _check_angles(angles: np.ndarray) -> np.ndarray:
    angles = np.asarray(angles, dtype=np.float64)
    if angles.shape[-1:] != (len(JOINT_NAMES),):
        raise DemoscrubError(f"expected joint angles [..., 8] in the order {JOINT_NAMES}, "
                             f"got shape {angles.shape}")
    return angles


def forward_kinematics(
    angles: np.ndarray, geometry: ArmGeometry = NAO_ARMS, hands: bool = False
) -> np.ndarray:
    """Joint positions ``[..., 6, 3]`` (mm, torso frame) for arm angles ``[..., 8]``.

    Rows follow :data:`KEYPOINT_NAMES`; with ``hands`` two more rows (:data:`HAND_NAMES`) give the
    hand centres, ``[..., 8, 3]``.
    """
    angles = _check_angles(angles)
    batch = angles.shape[:-1]
    arms, hand_rows = [], []
    for side, joints in ((1.0, angles[..., :4]), (-1.0, angles[..., 4:])):
        pitch, roll, yaw, elbow_roll = np.moveaxis(joints, -1, 0)
        shoulder = _vector(batch, 0.0, side * np.asarray(geometry.shoulder_offset_y),
                           geometry.shoulder_offset_z)
        upper = rotation_y(pitch) @ rotation_z(roll)
        elbow = shoulder + _apply(upper, _vector(
            batch, geometry.upper_arm_length, side * np.asarray(geometry.elbow_offset_y), 0.0))
        lower = upper @ rotation_x(yaw) @ rotation_z(elbow_roll)
        wrist = elbow + _apply(lower, _vector(batch, geometry.lower_arm_length, 0.0, 0.0))
        arms += [shoulder, elbow, wrist]
        if hands:
            hand_rows.append(wrist + _apply(lower, _vector(
                batch, geometry.hand_offset_x, 0.0, -np.asarray(geometry.hand_offset_z))))
    return np.stack(arms + hand_rows, axis=-2)


def inverse_kinematics(positions: np.ndarray, geometry: ArmGeometry = NAO_ARMS) -> np.ndarray:
    """Arm angles ``[..., 8]`` that put the shoulders, elbows and wrists at ``positions``.

    ``positions`` is ``[..., 6, 3]`` in the rows of :data:`KEYPOINT_NAMES` (extra rows are
    ignored). The solution is analytic: the upper-arm direction gives ShoulderPitch and
    ShoulderRoll (the branch with the upper arm not pointing backwards past the shoulder's sides,
    which holds inside the hardware limits); the forearm direction seen from the upper arm gives
    ElbowRoll (its sign fixed by the side: negative on the left, positive on the right) and
    ElbowYaw. A straight elbow leaves ElbowYaw without effect on the wrist: it is returned as 0.
    Only the ratio of the elbow offset to the upper-arm length of ``geometry`` is used, so any
    uniformly scaled chain is inverted exactly. Results are not clipped to any limits.
    """
    positions = np.asarray(positions, dtype=np.float64)
    if positions.shape[-2:] not in ((6, 3), (8, 3)):
        raise DemoscrubError(f"expected positions [..., 6, 3] in the rows {KEYPOINT_NAMES}, "
                             f"got shape {positions.shape}")
    arms = []
    for side, rows in ((1.0, slice(0, 3)), (-1.0, slice(3, 6))):
        shoulder, elbow, wrist = np.moveaxis(positions[..., rows, :], -2, 0)
        upper_vec = elbow - shoulder
        # The elbow offset tilts the shoulder-to-elbow line away from the rolled x axis by this.
        tilt = np.arctan2(side * np.asarray(geometry.elbow_offset_y), geometry.upper_arm_length)
        sin_lateral = upper_vec[..., 1] / np.linalg.norm(upper_vec, axis=-1)
        roll = np.arcsin(np.clip(sin_lateral, -1.0, 1.0)) - tilt
        pitch = np.arctan2(-upper_vec[..., 2], upper_vec[..., 0])
        upper = rotation_y(pitch) @ rotation_z(roll)
        forearm = _apply(np.swapaxes(upper, -1, -2), wrist - elbow)
        forearm = forearm / np.linalg.norm(forearm, axis=-1, keepdims=True)
        elbow_roll = -side * np.arccos(np.clip(forearm[..., 0], -1.0, 1.0))
        # forearm = (cos er, sin er cos ey, sin er sin ey): divide out the sign of sin er.
        bent = np.hypot(forearm[..., 1], forearm[..., 2]) > STRAIGHT_ELBOW_SINE
        yaw = np.where(bent, np.arctan2(-side * forearm[..., 2], -side * forearm[..., 1]), 0.0)
        arms += [pitch, roll, yaw, elbow_roll]
    return np.stack(arms, axis=-1)
