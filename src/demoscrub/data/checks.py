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
