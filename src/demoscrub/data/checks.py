"""Checks on the values of a demonstration set that a numerically valid file can still fail."""

from __future__ import annotations

import numpy as np

from demoscrub.data.demoset import DemoSet, show
from demoscrub.errors import DemoscrubError

#: Robust standard deviations (1.4826 x the median absolute deviation) beyond which a value lies
#: outside any plausible range of a recorded feature. A normal variable exceeds 10 with
#: probability 1e-23; 1000 leaves heavy-tailed real features alone and catches unit mistakes,
#: sentinels (1e9, -999999) and overflowed sensors.
PLAUSIBLE_SPREAD = 1000.0


def check_trainable(demos: DemoSet) -> None:
    """Refuse values so large that the float64 sums of training overflow (e.g. 1e308)."""
    for values, names in ((demos.states, demos.state_names), (demos.actions, demos.action_names)):
        with np.errstate(over="ignore", invalid="ignore"):
            squares = np.sum(values * values, axis=0)
        bad = np.flatnonzero(~np.isfinite(squares))
        if bad.size:
            col = int(bad[0])
            row = int(np.argmax(np.abs(values[:, col])))
            raise DemoscrubError(
                f"{demos.source}: {demos.where(row)}, column {names[col]!r}: "
                f"{show(values[row, col])} is too large to train on (its square overflows)"
            )


def implausible_rows(values: np.ndarray, spread: float = PLAUSIBLE_SPREAD) -> np.ndarray:
    """Rows holding a value more than ``spread`` robust standard deviations from its column's
    median. A column whose median absolute deviation is zero is scaled by max(|median|, 1)."""
    values = np.asarray(values, dtype=np.float64)
    median = np.median(values, axis=0)
    scale = 1.4826 * np.median(np.abs(values - median), axis=0)
    scale = np.where(scale > 0, scale, np.maximum(np.abs(median), 1.0))
    with np.errstate(over="ignore", invalid="ignore"):
        far = np.abs(values - median) > spread * scale
    return np.flatnonzero(far.any(axis=1))


def implausible_warning(demos: DemoSet, listed: int = 5) -> str | None:
    """One line naming the demonstrations with implausible states or actions, or None."""
    rows = np.union1d(implausible_rows(demos.states), implausible_rows(demos.actions))
    if rows.size == 0:
        return None
    where = ", ".join(demos.where(r) for r in rows[:listed])
    more = f" and {rows.size - listed} more" if rows.size > listed else ""
    return (
        f"{demos.source}: {rows.size} demonstration(s) hold values more than "
        f"{PLAUSIBLE_SPREAD:g} robust standard deviations from their column's median, beyond "
        f"any plausible range ({where}{more}); they will dominate the policy and its scores"
    )


def undetected_joints(demos: DemoSet) -> list[tuple[int, str]]:
    """(row, joint) for every 2-D key joint of a state at exactly (0, 0): where OpenPose and
    tools after it write a joint they did not detect. Joints are the state columns ``J_x`` and
    ``J_y`` of one stem ``J``."""
    names = list(demos.state_names)
    found: list[tuple[int, str]] = []
    for col, name in enumerate(names):
        if not name.endswith("_x") or f"{name[:-2]}_y" not in names:
            continue
        y = names.index(f"{name[:-2]}_y")
        rows = np.flatnonzero((demos.states[:, col] == 0) & (demos.states[:, y] == 0))
        found += [(int(r), name[:-2].removeprefix("state.")) for r in rows]
    return sorted(found)


def undetected_warning(demos: DemoSet, listed: int = 3) -> str | None:
    """One line naming the demonstrations with a key joint at (0, 0), or None."""
    found = undetected_joints(demos)
    if not found:
        return None
    rows = sorted({row for row, _ in found})
    where = ", ".join(f"{demos.where(row)} {joint}" for row, joint in found[:listed])
    more = f" and {len(found) - listed} more" if len(found) > listed else ""
    return (
        f"{demos.source}: {len(rows)} demonstration(s) have a key joint at exactly (0, 0), "
        f"where pose estimators write a joint they did not detect ({where}{more}); a policy "
        f"often fits them, and --detector kinematic (the Nao layout) flags them"
    )
