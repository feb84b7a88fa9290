"""Real human motion for the Nao benchmark: the DeepMimic humanoid clips that pybullet ships,
retargeted to the Nao's arm angles.

The package ``pybullet`` installs motion-capture clips of one human actor in
``pybullet_data/data/motions/humanoid3d_<name>.txt`` (DeepMimic's format, read by pybullet's own
``pybullet_envs.deep_mimic.env.motion_capture_data``). A clip is JSON with ``"Frames"``: one list of
44 numbers per frame, in the order of :data:`FRAME_LAYOUT`: the frame's duration (s), the root's
position, then per joint of the humanoid a rotation relative to its parent link, a unit quaternion
stored ``w, x, y, z`` for the spherical joints (pybullet's ``humanoid_pose_interpolator`` reorders
them to its ``x, y, z, w``) and one angle (rad) for the hinges (knees and elbows).

The humanoid (``pybullet_data/humanoid/humanoid.urdf``) is y up, x forward and z to its right. At
rest every limb hangs along -y of its parent: the elbow joint sits at (0, -1.099, 0) in the upper
arm's frame and the wrist at (0, -1.036, 0) in the forearm's. The elbow is a hinge about the upper
arm's z: a positive angle swings the forearm forward (the clips' elbow angles are 0 .. 2.4). The
walk clip shows it: the upper arms hang (-0.94 down) and swing 0.33 forward and back in antiphase.

Retargeting (:func:`retarget`): the upper-arm and forearm directions follow from the shoulder's
rotation and the elbow's angle alone, in the chest's frame, so the torso's lean, turn and height do
not count, as for an upper-body imitation. In the Nao torso frame (x forward, y left, z up) the
Nao's elbow and wrist are placed along these directions at the Nao's own distances and
:func:`demoscrub.nao.kinematics.inverse_kinematics` gives the 8 angles, which
:func:`nao_poses` clips to the hardware limits: where the human's arm is outside the Nao's reach
(an elbow bent more than 88 degrees, an arm swung far behind the back, a nearly straight elbow,
whose ElbowYaw the Nao's elbow offset asks beyond its range), the robot stops at its limit.

Clips used (:data:`CLIPS`): those of a standing performer, as in front of a camera: the torso never
past horizontal and within 60 degrees of upright in at least two thirds of the frames
(:func:`standing`). The arms of all of them move (a mean 12-49 degrees from each clip's mean
upper-arm direction). Left out: backflip, cartwheel, crawl, roll, spin and both get-ups, whose
torso is upside down, lying or horizontal and whose arms mostly bear the body's weight.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from demoscrub.errors import DemoscrubError
from demoscrub.nao.kinematics import (
    ELBOW_OFFSET_Y,
    LOWER_ARM_LENGTH,
    SHOULDER_OFFSET_Y,
    SHOULDER_OFFSET_Z,
    UPPER_ARM_LENGTH,
    inverse_kinematics,
)
from demoscrub.nao.limits import HARDWARE_LIMITS, clip_to

#: Standing clips, in the order of their behaviour codes in the ``mocap`` regime.
CLIPS: tuple[str, ...] = ("walk", "run", "jump", "punch", "kick", "spinkick", "dance_a", "dance_b")

#: Columns of one frame: (name, width); width 4 is a quaternion (w, x, y, z), 1 a hinge angle.
FRAME_LAYOUT: tuple[tuple[str, int], ...] = (
    ("duration", 1), ("root_position", 3), ("root", 4), ("chest", 4), ("neck", 4),
    ("right_hip", 4), ("right_knee", 1), ("right_ankle", 4), ("right_shoulder", 4),
    ("right_elbow", 1), ("left_hip", 4), ("left_knee", 1), ("left_ankle", 4),
    ("left_shoulder", 4), ("left_elbow", 1),
)
FRAME_WIDTH = sum(width for _, width in FRAME_LAYOUT)
#: Below this norm a stored quaternion is no rotation (the clips' least is 0.58, a kicking hip).
LEAST_QUATERNION_NORM = 0.1

#: Rest direction of every limb in its parent's frame (humanoid.urdf); the elbow hinges about z.
REST_LIMB = np.array([0.0, -1.0, 0.0])
#: Rows: the Nao torso frame's x (forward), y (left), z (up) in the humanoid's frame.
HUMANOID_TO_TORSO = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

#: Standing: the torso within this angle (rad) of upright in at least UPRIGHT_SHARE of the frames.
UPRIGHT_ANGLE = np.pi / 3
UPRIGHT_SHARE = 2 / 3

for _array in (REST_LIMB, HUMANOID_TO_TORSO):
    _array.setflags(write=False)


@dataclass(frozen=True)
class Clip:
    """One motion-capture clip: ``rotations[joint]`` ``[n, 4]`` unit quaternions (w, x, y, z) of
    the spherical joints and the root, ``hinges[joint]`` ``[n]`` angles (rad) of the knees and
    elbows, ``root_position`` ``[n, 3]``; ``frame_duration`` (s) between two frames."""

    name: str
    frame_duration: float
    root_position: np.ndarray
    rotations: dict[str, np.ndarray]
    hinges: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.root_position)


def parse_clip(text: str, name: str) -> Clip:
    """The clip in DeepMimic's JSON ``text``; quaternions are normalised to unit length.

    Raises a :class:`DemoscrubError` naming the first bad frame for anything but frames of
    :data:`FRAME_WIDTH` finite numbers with a positive first duration and quaternions of norm at
    least :data:`LEAST_QUATERNION_NORM`.
    """
    try:
        frames = np.asarray(json.loads(text)["Frames"], dtype=np.float64)
    except (ValueError, KeyError, TypeError) as exc:
        raise DemoscrubError(f"not a DeepMimic motion clip (JSON with 'Frames' lists of "
                             f"{FRAME_WIDTH} numbers): {exc}") from None
    if frames.ndim != 2 or frames.shape[1] != FRAME_WIDTH or not len(frames):
        raise DemoscrubError(f"expected frames of {FRAME_WIDTH} numbers, got an array of shape "
                             f"{frames.shape}")
    bad = ~np.isfinite(frames).all(axis=1)
    if bad.any():
        raise DemoscrubError(f"frame {np.flatnonzero(bad)[0]} holds a non-finite number")
    if frames[0, 0] <= 0:
        raise DemoscrubError(f"the first frame's duration is {frames[0, 0]}, expected > 0")
    columns, start = {}, 0
    for joint, width in FRAME_LAYOUT:
        columns[joint] = frames[:, start:start + width]
        start += width
    rotations, hinges = {}, {}
    for joint, width in FRAME_LAYOUT[2:]:
        if width == 1:
            hinges[joint] = columns[joint][:, 0]
            continue
        norm = np.linalg.norm(columns[joint], axis=1, keepdims=True)
        if (norm < LEAST_QUATERNION_NORM).any():
            raise DemoscrubError(f"frame {np.flatnonzero(norm < LEAST_QUATERNION_NORM)[0]} has a "
                                 f"{joint} quaternion of norm below {LEAST_QUATERNION_NORM}")
        rotations[joint] = columns[joint] / norm
    return Clip(name, float(frames[0, 0]), columns["root_position"], rotations, hinges)


def quaternion_matrix(quaternion: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` of unit quaternions ``[..., 4]`` stored w, x, y, z."""
    w, x, y, z = np.moveaxis(np.asarray(quaternion, dtype=np.float64), -1, 0)
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=-1).reshape(*w.shape, 3, 3)


def _hinge_matrix(angle: np.ndarray) -> np.ndarray:
    c, s, one, zero = np.cos(angle), np.sin(angle), np.ones_like(angle), np.zeros_like(angle)
    return np.stack([c, -s, zero, s, c, zero, zero, zero, one], axis=-1).reshape(*c.shape, 3, 3)


def arm_directions(clip: Clip) -> tuple[np.ndarray, np.ndarray]:
    """Unit upper-arm and forearm directions ``[n, 2, 3]`` (left arm, then right) of every frame,
    in the Nao torso frame attached to the humanoid's chest (x forward, y left, z up)."""
    upper, forearm = [], []
    for side in ("left", "right"):
        shoulder = quaternion_matrix(clip.rotations[f"{side}_shoulder"])
        elbow = shoulder @ _hinge_matrix(clip.hinges[f"{side}_elbow"])
        upper.append(HUMANOID_TO_TORSO @ shoulder @ REST_LIMB)
        forearm.append(HUMANOID_TO_TORSO @ elbow @ REST_LIMB)
    return np.stack(upper, axis=1), np.stack(forearm, axis=1)


def retarget(upper: np.ndarray, forearm: np.ndarray) -> np.ndarray:
    """Nao arm angles ``[n, 8]`` (not clipped) whose shoulder-to-elbow and elbow-to-wrist
    directions are ``upper`` and ``forearm`` ``[n, 2, 3]`` (left arm, then right; unit vectors in
    the torso frame), wherever the analytic inverse reaches them."""
    upper, forearm = np.asarray(upper, dtype=np.float64), np.asarray(forearm, dtype=np.float64)
    positions = np.empty((len(upper), 6, 3))
    upper_length = np.hypot(UPPER_ARM_LENGTH, ELBOW_OFFSET_Y)
    for arm, (side, rows) in enumerate(((1.0, slice(0, 3)), (-1.0, slice(3, 6)))):
        shoulder = np.array([0.0, side * SHOULDER_OFFSET_Y, SHOULDER_OFFSET_Z])
        elbow = shoulder + upper_length * upper[:, arm]
        wrist = elbow + LOWER_ARM_LENGTH * forearm[:, arm]
        positions[:, rows] = np.stack(np.broadcast_arrays(shoulder, elbow, wrist), axis=1)
    return inverse_kinematics(positions)


def nao_poses(clip: Clip) -> np.ndarray:
    """The Nao's copy ``[n, 8]`` of every frame of ``clip``, inside the hardware limits."""
    return clip_to(retarget(*arm_directions(clip)), HARDWARE_LIMITS)


def standing(clip: Clip) -> bool:
    """Whether the clip's torso is never past horizontal and within :data:`UPRIGHT_ANGLE` of
    upright in at least :data:`UPRIGHT_SHARE` of its frames (the world is y up)."""
    chest = quaternion_matrix(clip.rotations["root"]) @ quaternion_matrix(clip.rotations["chest"])
    up = chest[:, 1, 1]
    return bool(up.min() > 0 and (up > np.cos(UPRIGHT_ANGLE)).mean() >= UPRIGHT_SHARE)


def motions_folder() -> Path:
    """The folder of the humanoid clips in the installed ``pybullet`` package."""
    try:
        import pybullet_data
    except ImportError:
        raise DemoscrubError("the mocap regime reads the motion clips of the pybullet package, "
                             "which is not installed: pip install 'demoscrub[mocap]'") from None
    return Path(pybullet_data.getDataPath()) / "data" / "motions"


def _clip_path(name: str, folder: Path | None = None) -> Path:
    return (motions_folder() if folder is None else Path(folder)) / f"humanoid3d_{name}.txt"


def read_clip(name: str, folder: Path | None = None) -> Clip:
    """The clip ``humanoid3d_<name>.txt`` of ``folder`` (default: pybullet's motions folder)."""
    path = _clip_path(name, folder)
    try:
        text = path.read_text()
    except OSError as exc:
        raise DemoscrubError(f"{path}: cannot read the motion clip ({exc.strerror}); reinstall "
                             "pybullet: pip install --force-reinstall 'pybullet>=3.2.6'") from None
    try:
        return parse_clip(text, name)
    except DemoscrubError as exc:
        raise DemoscrubError(f"{path}: {exc}") from None


def read_clips(names: tuple[str, ...] = CLIPS, folder: Path | None = None) -> tuple[Clip, ...]:
    """The clips ``names``, read once each."""
    return tuple(read_clip(name, folder) for name in names)


def data_version() -> str:
    """The installed pybullet's version, whose clips were read."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pybullet")
    except PackageNotFoundError:
        return "unknown"
