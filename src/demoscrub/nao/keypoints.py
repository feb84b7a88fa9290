"""Key joints of one person in one frame, and the 12-number state a policy reads from them.

Side convention: ``LShoulder`` is the performer's own left shoulder, as in OpenPose and MediaPipe.
A performer facing the camera shows it on the right half of the image.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from demoscrub.errors import DemoscrubError

#: The joints the state is built from, in state order.
ARM_JOINTS: tuple[str, ...] = ("LShoulder", "RShoulder", "LElbow", "RElbow", "LWrist", "RWrist")

#: Joints an estimator may add when it has them, for normalisations that need the torso.
TORSO_JOINTS: tuple[str, ...] = ("Neck", "LHip", "RHip")

#: State columns: pixel x and y of each arm joint, ``state.LShoulder_x`` first.
STATE_NAMES: tuple[str, ...] = tuple(f"state.{j}_{axis}" for j in ARM_JOINTS for axis in "xy")
#: Index in ARM_JOINTS of each joint's twin on the other side (LShoulder -> RShoulder).
OTHER_SIDE: tuple[int, ...] = tuple(
    ARM_JOINTS.index({"L": "R", "R": "L"}[j[0]] + j[1:]) for j in ARM_JOINTS
)


def swap_sides(states: np.ndarray) -> np.ndarray:
    """States ``[n, 12]`` with every left joint exchanged with its right twin: what a pose
    estimator that confused the performer's sides reports."""
    states = np.asarray(states)
    return states.reshape(len(states), -1, 2)[:, list(OTHER_SIDE)].reshape(states.shape)


class MissingJointsError(DemoscrubError):
    """Joints needed for the state are absent or below the confidence threshold.

    Attributes
    ----------
    joints
        Joint name -> its confidence (``nan`` when the estimator does not give that joint or gave
        numbers for it that are not finite).
    """

    def __init__(self, message: str, joints: dict[str, float]) -> None:
        super().__init__(message)
        self.joints = joints


@dataclass(frozen=True)
class Keypoints:
    """Estimated 2D joints of one person in one frame.

    Parameters
    ----------
    xy
        Pixel coordinates [J, 2] (x to the right, y down); ``nan`` where a joint was not detected.
    confidence
        Per-joint confidence [J] in [0, 1]; 0 where a joint was not detected; ``nan`` where the
        estimator's numbers for it (position or confidence) were not finite.
    names
        Joint names [J] (see :data:`ARM_JOINTS` and :data:`TORSO_JOINTS`).
    image_size
        (width, height) in pixels, when known.
    source
        The file or frame the joints came from, for messages and demonstration ids.
    people
        How many people the estimator saw; with several, these are the most confident one's joints.
    """

    xy: np.ndarray
    confidence: np.ndarray
    names: tuple[str, ...]
    image_size: tuple[int, int] | None = None
    source: str = "<memory>"
    people: int = 1

    def __post_init__(self) -> None:
        xy = np.asarray(self.xy, dtype=np.float64)
        confidence = np.asarray(self.confidence, dtype=np.float64)
        names = tuple(self.names)
        if xy.shape != (len(names), 2) or confidence.shape != (len(names),):
            raise DemoscrubError(
                f"{self.source}: {len(names)} joint names need xy [{len(names)}, 2] and confidence "
                f"[{len(names)}], got {xy.shape} and {confidence.shape}"
            )
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "confidence", confidence)
        object.__setattr__(self, "names", names)

    def joint(self, name: str) -> tuple[np.ndarray, float]:
        """Pixel position and confidence of ``name``; (nan, nan) and 0 when not given."""
        if name not in self.names:
            return np.full(2, np.nan), 0.0
        i = self.names.index(name)
        return self.xy[i], float(self.confidence[i])


def to_state(kp: Keypoints, min_confidence: float = 0.3) -> np.ndarray:
    """The state [12] in :data:`STATE_NAMES` order: pixel x, y of each arm joint.

    Raises
    ------
    MissingJointsError
        Naming every arm joint that is absent, not finite (NaN or infinite position or
        confidence), or below ``min_confidence``; a state is never filled in with zeros or guesses.
    """
    if kp.people == 0:
        raise MissingJointsError(f"{kp.source}: no person detected", dict.fromkeys(ARM_JOINTS, 0.0))
    state = np.empty(2 * len(ARM_JOINTS))
    missing: dict[str, float] = {}
    listed: list[str] = []
    for i, name in enumerate(ARM_JOINTS):
        xy, confidence = kp.joint(name)
        if name not in kp.names:
            missing[name], why = float("nan"), "not estimated"
        elif not np.isfinite(confidence) or (
            confidence >= min_confidence and not np.isfinite(xy).all()
        ):
            missing[name], why = float("nan"), "not finite"
        elif confidence < min_confidence:
            missing[name], why = confidence, f"{confidence:.2f}"
        else:
            state[2 * i : 2 * i + 2] = xy
            continue
        listed.append(f"{name} ({why})")
    if missing:
        raise MissingJointsError(
            f"{kp.source}: joints missing or below confidence {min_confidence:g}: "
            f"{', '.join(listed)}",
            missing,
        )
    return state


def frame_order_key(name: str) -> tuple:
    """Sort key putting frame names in the order a person reads them (``f2`` before ``f10``)."""
    return tuple(
        (0, int(part), "") if part.isdigit() else (1, 0, part)
        for part in re.split(r"(\d+)", name)
        if part
    )
