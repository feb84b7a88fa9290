"""Recording demonstrations by kinesthetic teaching: the performer's key joints in each frame paired
with the arm angles a human set on the robot for that pose.

The result is a demonstration set in the core's format: states :data:`STATE_NAMES` (pixels),
actions ``action.<joint>`` in the order of :data:`demoscrub.nao.limits.JOINT_NAMES` (radians),
``id`` = frame label. Frames whose joints are missing or whose angles are unknown are skipped and
reported, never filled in.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from demoscrub.data.demoset import DemoSet
from demoscrub.errors import DemoscrubError
from demoscrub.nao.keypoints import STATE_NAMES, Keypoints, MissingJointsError, to_state
from demoscrub.nao.limits import JOINT_NAMES
from demoscrub.robot.perception.sources import Frame

ACTION_NAMES: tuple[str, ...] = tuple(f"action.{name}" for name in JOINT_NAMES)

#: Arm angles [8] for the frame at (position, label), or None when there are none for it.
AnglesFor = Callable[[int, str], "np.ndarray | None"]


def _label_key(label: str) -> str:
    # Numbered frames match however they are padded: "12" in a table is frame file "000012".
    return str(int(label)) if label.isdigit() else label


@dataclass(frozen=True)
class AngleTable:
    """Arm angles taught for each frame, as given in a file.

    With ``labels`` a row belongs to the frame with that label (numbers match regardless of zero
    padding); without, row ``i`` belongs to the ``i``-th frame of the source.
    """

    values: np.ndarray
    labels: tuple[str, ...] | None = None
    source: str = "<memory>"
    _rows: dict[str, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        rows: dict[str, int] = {}
        for i, label in enumerate(self.labels or ()):
            key = _label_key(label)
            if key in rows:
                raise DemoscrubError(
                    f"{self.source}: row {i}, column 'frame': frame {label!r} again "
                    f"(first at row {rows[key]})"
                )
            rows[key] = i
        object.__setattr__(self, "_rows", rows)

    def lookup(self, position: int, label: str) -> np.ndarray | None:
        """The angles [8] for the frame at ``position`` with ``label``, or None."""
        if self.labels is None:
            return self.values[position] if position < len(self.values) else None
        row = self._rows.get(_label_key(label))
        return None if row is None else self.values[row]

    def unmatched(self, labels: list[str]) -> list[str]:
        """Rows that none of the frames ``labels`` (in source order) matched, by frame or row."""
        if self.labels is None:
            return [f"row {i}" for i in range(len(labels), len(self.values))]
        seen = {_label_key(label) for label in labels}
        return [label for label in self.labels if _label_key(label) not in seen]


def angle_table(table: pd.DataFrame, source: str = "<memory>") -> AngleTable:
    """Validate a table with the 8 joint columns (radians) and an optional ``frame`` column."""
    missing = [name for name in JOINT_NAMES if name not in table.columns]
    if missing:
        raise DemoscrubError(
            f"{source}: missing angle column(s) {', '.join(missing)}; expected frame (optional) "
            f"and {', '.join(JOINT_NAMES)}"
        )
    values = np.empty((len(table), len(JOINT_NAMES)))
    for j, name in enumerate(JOINT_NAMES):
        column = pd.to_numeric(table[name], errors="coerce").to_numpy(dtype=float, na_value=np.nan)
        bad = ~np.isfinite(column)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise DemoscrubError(
                f"{source}: row {row}, column {name!r}: {table[name].iloc[row]!r} is not a "
                "finite angle in radians"
            )
        values[:, j] = column
    labels = None
    if "frame" in table.columns:
        frames = table["frame"]
        if frames.isna().any():
            row = int(np.flatnonzero(frames.isna().to_numpy())[0])
            raise DemoscrubError(f"{source}: row {row}, column 'frame': missing frame label")
        labels = tuple(str(label).strip() for label in frames)
    return AngleTable(values, labels, source)


def read_angles(path: str | os.PathLike) -> AngleTable:
    """Read an angle table from CSV: columns ``frame`` (optional) and the 8 joint names."""
    path = Path(path)
    if not path.is_file():
        raise DemoscrubError(f"{path}: no such file")
    try:
        table = pd.read_csv(path, dtype={"frame": str})
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise DemoscrubError(f"{path}: cannot be read as CSV: {exc}") from exc
    return angle_table(table, str(path))


@contextlib.contextmanager
def robot_angles(url: str) -> Iterator[AnglesFor]:
    """Read the measured arm angles from a robot at each frame (ALMotion.getAngles with sensors).

    The arms must be free to move (stiffness 0) while the human poses them; this only reads.
    """
    from demoscrub.robot.bridge import NaoBridge

    with NaoBridge(url) as robot:
        yield lambda position, label: np.asarray(
            robot.get_angles(list(JOINT_NAMES), True), dtype=float
        )


@dataclass
class Recording:
    """What a recording produced.

    Attributes
    ----------
    demoset
        The recorded demonstrations (None when no frame could be used).
    labels
        Every frame the source gave, in order.
    skipped
        (frame label, reason) of each frame left out.
    crowded
        Frames in which several people were seen (the most confident one was used).
    interruption
        What ended the recording early: Ctrl-C, or a SIGTERM or SIGHUP raised like it; what was
        recorded until then is kept. None when the frames ran out.
    """

    demoset: DemoSet | None
    labels: list[str]
    skipped: list[tuple[str, str]]
    crowded: list[str]
    interruption: KeyboardInterrupt | None = None

    @property
    def interrupted(self) -> bool:
        """Whether Ctrl-C or a signal raised like it ended the recording."""
        return self.interruption is not None


def record_demonstrations(
    frames: Iterable[Frame],
    angles_for: AnglesFor,
    estimate: Callable[[np.ndarray, str], Keypoints] | None = None,
    episode: str | None = None,
    min_confidence: float = 0.3,
) -> Recording:
    """Pair each frame's state with the angles taught for it.

    Parameters
    ----------
    frames
        ``(label, image or Keypoints)`` pairs, e.g. a source from
        :func:`demoscrub.robot.perception.sources.open_source`.
    angles_for
        The angles [8] of the frame at (position, label), e.g. :meth:`AngleTable.lookup` or
        :func:`robot_angles`; it is asked as soon as a frame arrives, before pose estimation, so
        that live angles are read as close as possible to the moment the image was taken.
    estimate
        Turns an image into Keypoints (e.g. ``MediaPipePose.estimate``); needed for image frames.
    episode
        Episode label given to every demonstration.
    """
    labels: list[str] = []
    skipped: list[tuple[str, str]] = []
    crowded: list[str] = []
    states, actions, ids = [], [], []
    interruption = None
    try:
        for position, (label, item) in enumerate(frames):
            labels.append(label)
            angles = angles_for(position, label)
            if angles is None:
                skipped.append((label, f"{label}: no angles for this frame"))
                continue
            angles = np.asarray(angles, dtype=float)
            if angles.shape != (len(JOINT_NAMES),) or not np.isfinite(angles).all():
                reason = f"{label}: angles {angles.tolist()} are not 8 finite values"
                skipped.append((label, reason))
                continue
            if isinstance(item, Keypoints):
                keypoints = item
            elif estimate is None:
                raise DemoscrubError(f"{label}: an image frame needs a pose estimator")
            else:
                keypoints = estimate(item, label)
            if keypoints.people > 1:
                crowded.append(label)
            try:
                states.append(to_state(keypoints, min_confidence))
            except MissingJointsError as exc:
                skipped.append((label, str(exc)))
                continue
            actions.append(angles)
            ids.append(label)
    except KeyboardInterrupt as stop:
        interruption = stop
    demoset = None
    if ids:
        demoset = DemoSet(
            np.array(states),
            np.array(actions),
            list(STATE_NAMES),
            list(ACTION_NAMES),
            ids=np.array(ids),
            episodes=None if episode is None else np.array([episode] * len(ids)),
            source="recording",
        )
    return Recording(demoset, labels, skipped, crowded, interruption)
