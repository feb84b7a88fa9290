"""Upper-body behaviours a performer facing a camera shows, as distributions over the 8 arm angles.

An arm :class:`Primitive` is written for the left arm as (ShoulderPitch, ShoulderRoll, ElbowYaw,
ElbowRoll) in the Nao's conventions: a mean, a per-joint spread (standard deviation) and the
amplitude of the slow motion a performer makes while holding or performing it. The right arm uses
the mirror image (:func:`mirror_arm`: rolls and yaw change sign). A :class:`Behaviour` pairs a
primitive per arm with a relative frequency.

The distribution of one pose is: behaviour ~ categorical(frequencies); per arm, angles ~
Normal(mean, spread^2) independently per joint, clipped to the hardware limits (a performer's
pose the Nao cannot copy is copied at its limit). All arms are in front of or beside the body
except for the hands on the hips (elbows slightly behind the shoulders), the way people face a
camera; this prior, not the image, is what settles most of the depth ambiguity of a 2D pose (see
docs/benchmark.md). ElbowYaw does not show in the image when the elbow is nearly straight: for
straight-arm primitives its mean is the habitual value a demonstrator leaves the robot at, and its
spread is the variation of that habit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from demoscrub.nao.kinematics import MIRROR_SIGNS as MIRROR
from demoscrub.nao.limits import HARDWARE_LIMITS, clip_to

#: Per-joint sway (rad) of a performer holding a static pose across the frames of a recording.
SWAY = (0.04, 0.03, 0.05, 0.05)


@dataclass(frozen=True)
class Primitive:
    """One arm's part of a behaviour, as left-arm angles (rad)."""

    name: str
    mean: tuple[float, float, float, float]
    spread: tuple[float, float, float, float]
    motion: tuple[float, float, float, float] = SWAY


@dataclass(frozen=True)
class Behaviour:
    """A whole upper-body behaviour: a primitive per arm and its relative frequency."""

    name: str
    left: Primitive
    right: Primitive
    frequency: float = 1.0


# Means were set from the limb directions each pose shows (torso frame, x forward, y left, z up);
# the comments give the upper-arm and forearm directions of the mean.
REST = Primitive("rest", (1.45, 0.12, -1.2, -0.35), (0.12, 0.08, 0.25, 0.2))  # down, fore fwd
UP = Primitive("up", (-1.45, 0.15, -1.0, -0.2), (0.15, 0.1, 0.12, 0.15))  # straight up
RAISED_WIDE = Primitive("raised wide", (-1.4, 0.5, -1.0, -0.2), (0.15, 0.15, 0.12, 0.15))  # up, out
SIDE = Primitive("side", (0.1, 1.2, -0.8, -0.15), (0.3, 0.1, 0.12, 0.12))  # out, horizontal
SIDE_LOW = Primitive("side low", (1.2, 0.75, -1.0, -0.2), (0.2, 0.15, 0.12, 0.15))  # out and down
FORWARD = Primitive("forward", (0.0, 0.08, -1.0, -0.15), (0.18, 0.1, 0.12, 0.12))  # to the camera
FORWARD_LOW = Primitive("forward low", (0.75, 0.1, -1.0, -0.2), (0.2, 0.1, 0.12, 0.15))
POINT_SIDE = Primitive("point side", (0.05, 0.75, -1.0, -0.1), (0.3, 0.2, 0.12, 0.1))  # out, fwd
WAVE = Primitive(  # upper arm out, forearm up, swinging in the frontal plane
    "wave", (0.0, 1.15, -1.55, -1.1), (0.25, 0.12, 0.2, 0.2), (0.05, 0.04, 0.1, 0.35)
)
HAND_UP = Primitive("hand up", (0.05, 1.2, -1.55, -1.45), (0.2, 0.1, 0.15, 0.08))  # out; fore up
CHEST = Primitive("chest", (1.26, 0.06, -0.55, -1.45), (0.15, 0.08, 0.25, 0.1))  # down; fore inward
HIP = Primitive("hip", (1.9, 0.56, -0.5, -1.35), (0.12, 0.12, 0.25, 0.12))  # out, back; fore to hip
CLASP = Primitive("clasp", (1.3, 0.0, -0.85, -1.3), (0.12, 0.08, 0.25, 0.15))  # hands meet in front
FOREARM_FORWARD = Primitive(  # upper arm down, forearm towards the camera
    "forearm forward", (1.26, 0.05, -1.57, -1.3), (0.15, 0.1, 0.25, 0.15)
)


def _both(name: str, primitive: Primitive, frequency: float = 1.0) -> Behaviour:
    return Behaviour(name, primitive, primitive, frequency)


def _one_arm(name: str, primitive: Primitive, other: Primitive = REST) -> tuple[Behaviour, ...]:
    return (Behaviour(f"{name} (left)", primitive, other, 0.5),
            Behaviour(f"{name} (right)", other, primitive, 0.5))


BEHAVIOURS: tuple[Behaviour, ...] = (
    _both("arms down", REST),
    _both("arms raised", UP),
    _both("arms raised wide", RAISED_WIDE),
    _both("arms out to the side", SIDE),
    _both("arms out low", SIDE_LOW),
    _both("arms forward", FORWARD),
    _both("reaching forward low", FORWARD_LOW),
    _both("hands up", HAND_UP),
    _both("hands on the chest", CHEST),
    _both("hands on the hips", HIP),
    _both("hands together", CLASP),
    _both("forearms forward", FOREARM_FORWARD),
    *_one_arm("hand raised", UP),
    *_one_arm("pointing sideways", POINT_SIDE),
    *_one_arm("pointing forward", FORWARD),
    *_one_arm("waving", WAVE),
    *_one_arm("one arm up, one out", RAISED_WIDE, SIDE_LOW),
    *_one_arm("hand on the chest", CHEST),
)

BEHAVIOUR_NAMES: tuple[str, ...] = tuple(b.name for b in BEHAVIOURS)


def mirror_arm(left_angles: np.ndarray) -> np.ndarray:
    """Right-arm angles ``[..., 4]`` whose pose mirrors the left-arm angles (and vice versa)."""
    return np.asarray(left_angles) * MIRROR


def _table(field: str, behaviours: tuple[Behaviour, ...]) -> np.ndarray:
    """``[B, 8]`` of a primitive field for both arms; only means change sign on the right, spreads
    and amplitudes are magnitudes."""
    rows = []
    for b in behaviours:
        left, right = np.array(getattr(b.left, field)), np.array(getattr(b.right, field))
        rows.append(np.concatenate([left, mirror_arm(right) if field == "mean" else right]))
    return np.array(rows)


def behaviour_means(behaviours: tuple[Behaviour, ...] = BEHAVIOURS) -> np.ndarray:
    """Mean 8-angle pose of each behaviour, ``[B, 8]`` in the order of JOINT_NAMES."""
    return _table("mean", behaviours)


def behaviour_spreads(behaviours: tuple[Behaviour, ...] = BEHAVIOURS) -> np.ndarray:
    """Per-joint standard deviation of each behaviour, ``[B, 8]``."""
    return _table("spread", behaviours)


def behaviour_motions(behaviours: tuple[Behaviour, ...] = BEHAVIOURS) -> np.ndarray:
    """Per-joint amplitude of each behaviour's slow motion across recorded frames, ``[B, 8]``."""
    return _table("motion", behaviours)


def behaviour_frequencies(behaviours: tuple[Behaviour, ...] = BEHAVIOURS) -> np.ndarray:
    """Probabilities of the behaviours, ``[B]``, summing to 1."""
    weights = np.array([b.frequency for b in behaviours])
    return weights / weights.sum()


def sample_behaviours(
    n: int, rng: np.random.Generator, behaviours: tuple[Behaviour, ...] = BEHAVIOURS
) -> np.ndarray:
    """Indices ``[n]`` into ``behaviours`` drawn with their frequencies."""
    return rng.choice(len(behaviours), size=n, p=behaviour_frequencies(behaviours))


def sample_poses(
    behaviour: np.ndarray,
    rng: np.random.Generator,
    style: np.ndarray | None = None,
    spread_scale: float = 1.0,
    behaviours: tuple[Behaviour, ...] = BEHAVIOURS,
) -> np.ndarray:
    """Angles ``[n, 8]`` of poses of the given behaviours, inside the hardware limits.

    Parameters
    ----------
    behaviour
        Behaviour index per pose, ``[n]``.
    style
        Offsets ``[n, 8]`` added to the behaviour means (a performer's way of showing them).
    spread_scale
        Factor on the behaviours' spreads (below 1 when ``style`` carries part of the variance).
    """
    behaviour = np.asarray(behaviour)
    mean = behaviour_means(behaviours)[behaviour]
    if style is not None:
        mean = mean + style
    noise = rng.standard_normal(mean.shape) * behaviour_spreads(behaviours)[behaviour]
    return clip_to(mean + spread_scale * noise, HARDWARE_LIMITS)
