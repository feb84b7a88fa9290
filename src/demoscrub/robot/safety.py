"""The safety layer between the policy's limiting filter and the robot: pure functions on angles.

The limiting filter keeps a policy inside the paper's joint ranges (Table II), which reach slightly
past the Nao's hardware limits; this layer keeps every command inside the hardware limits, caps the
change per frame so a jump in the estimated pose cannot swing an arm, and refuses outputs that are
not finite. Each decision says what was done and why, so the loop can print it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from demoscrub.errors import DemoscrubError
from demoscrub.nao.limits import HARDWARE_LIMITS, JOINT_NAMES, clip_to


@dataclass(frozen=True)
class SafetyDecision:
    """What to do with one frame's proposed pose.

    Attributes
    ----------
    angles : ndarray [8]
        The pose to command (``send``) or to keep holding (not ``send``), in ``JOINT_NAMES`` order.
    send : bool
        Whether a command goes to the robot this frame.
    reasons : tuple of str
        Why the pose differs from the proposal, empty when it was sent unchanged.
    """

    angles: np.ndarray
    send: bool
    reasons: tuple[str, ...] = ()


def hold(last_safe: np.ndarray, reason: str) -> SafetyDecision:
    """Send nothing and keep the last safe pose, for the stated ``reason``."""
    return SafetyDecision(np.asarray(last_safe, dtype=float).copy(), False, (reason,))


def make_safe(
    proposed: np.ndarray,
    last_safe: np.ndarray,
    max_delta: float,
    limits: np.ndarray = HARDWARE_LIMITS,
) -> SafetyDecision:
    """Turn a policy's proposed pose into a pose that is safe to send after ``last_safe``.

    Parameters
    ----------
    proposed : ndarray [8]
        The policy's output after its limiting filter, in ``JOINT_NAMES`` order.
    last_safe : ndarray [8]
        The pose last commanded (or measured before the first command).
    max_delta : float
        The largest change of any joint from ``last_safe`` in one frame, in radians.
    limits : ndarray [8, 2]
        Lower and upper bound of each joint, the Nao's hardware limits by default.

    Returns
    -------
    SafetyDecision
        Holds ``last_safe`` when any proposed angle is not finite; otherwise the proposal clipped to
        ``limits`` and then to within ``max_delta`` of ``last_safe``.
    """
    proposed = np.asarray(proposed, dtype=float)
    last_safe = np.asarray(last_safe, dtype=float)
    bad = ~np.isfinite(proposed)
    if bad.any():
        return hold(last_safe, f"non-finite output for {_joints(bad)}")
    reasons = []
    in_limits = clip_to(proposed, limits)
    clipped = in_limits != proposed
    if clipped.any():
        reasons.append(f"clipped to the hardware limits: {_joints(clipped)}")
    capped = np.clip(in_limits, last_safe - max_delta, last_safe + max_delta)
    slowed = capped != in_limits
    if slowed.any():
        reasons.append(f"change capped at {max_delta:g} rad: {_joints(slowed)}")
    return SafetyDecision(capped, True, tuple(reasons))


def check_speed(fraction_max_speed: float) -> float:
    """Return ``fraction_max_speed`` if it is a valid NAOqi speed fraction, in (0, 1]."""
    if not 0.0 < fraction_max_speed <= 1.0:
        raise DemoscrubError(
            "--speed must be a fraction of the maximum joint speed in (0, 1], "
            f"got {fraction_max_speed}"
        )
    return float(fraction_max_speed)


def check_max_delta(max_delta: float) -> float:
    """Return ``max_delta`` if it is a positive, finite change per frame in radians."""
    if not (np.isfinite(max_delta) and max_delta > 0.0):
        raise DemoscrubError(f"--max-delta must be a positive angle in radians, got {max_delta}")
    return float(max_delta)


def _joints(mask: np.ndarray) -> str:
    return ", ".join(name for name, flag in zip(JOINT_NAMES, mask, strict=True) if flag)
