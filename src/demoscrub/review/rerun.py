"""The review as a Rerun recording (``demoscrub review ... --rerun out.rrd``), for the viewer
robotics users already open their episodes in.

:func:`episode_series` is the functional core: each episode's frames in data order, with their
scores, flags, states, recorded and predicted actions. :func:`write_rrd` is the thin writer that
logs them with ``rerun-sdk`` (extra ``demoscrub[rerun]``) on the timeline ``frame`` (the index
within the episode), one entity subtree per episode::

    episodes/<episode>/score                      per-frame score
    episodes/<episode>/flagged                    1 on a flagged frame, else 0
    episodes/<episode>/log                        a text entry on each flagged frame
    episodes/<episode>/key_joints                 Nao layout: the 2D key joints (flagged: orange)
    episodes/<episode>/key_joints/bones           ... and the skeleton's line strips
    episodes/<episode>/angles/<joint>/recorded    Nao layout: recorded arm angles (rad)
    episodes/<episode>/angles/<joint>/predicted   ... and the policy's
    episodes/<episode>/state/<column>             other data: each state column
    episodes/<episode>/action/<column>/recorded   ... each action column, and the policy's
    episodes/<episode>/action/<column>/predicted
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from demoscrub.atomic import atomic_path
from demoscrub.data.demoset import DemoSet
from demoscrub.errors import DemoscrubError
from demoscrub.nao.keypoints import ARM_JOINTS
from demoscrub.pipeline import item_keys
from demoscrub.review.items import ReviewSet
from demoscrub.review.pictures import layout_of

#: The timeline every entity is logged on: the frame's index within its episode.
TIMELINE = "frame"
#: The label of the one sequence a set without episodes is exported as (frames = rows).
WHOLE_SET = "all"

# The side colours of robot/render.py (tab:blue, tab:red, grey), as RGB for Rerun.
LEFT_RGB, RIGHT_RGB, BODY_RGB = (31, 119, 180), (214, 39, 40), (153, 153, 153)
#: Key joints of a flagged frame: a colour neither side uses.
FLAGGED_RGB = (255, 127, 14)

#: The skeleton's bones among the arm joints, as (from, to, colour): robot/render.py's
#: PERFORMER_BONES without the hips, which the state does not hold.
BONES: tuple[tuple[str, str, tuple[int, int, int]], ...] = (
    ("LShoulder", "LElbow", LEFT_RGB),
    ("LElbow", "LWrist", LEFT_RGB),
    ("RShoulder", "RElbow", RIGHT_RGB),
    ("RElbow", "RWrist", RIGHT_RGB),
    ("LShoulder", "RShoulder", BODY_RGB),
)


@dataclass(frozen=True)
class EpisodeSeries:
    """One episode's frames in data order (frame ``t`` is row ``rows[t]`` of the set)."""

    label: str
    rows: np.ndarray
    ids: tuple[str, ...]
    scores: np.ndarray
    flagged: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    predicted: np.ndarray | None

    def __len__(self) -> int:
        return len(self.rows)


@dataclass(frozen=True)
class ReviewSeries:
    """Every episode of a review, with the column names and what the review was scored by."""

    episodes: tuple[EpisodeSeries, ...]
    layout: str
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    summary: str


def episode_series(
    train: DemoSet, review: ReviewSet, predicted: np.ndarray | None = None
) -> ReviewSeries:
    """Split ``train`` into its episodes (in order of first appearance) with the review's
    per-frame scores and flags; a set without episodes is one sequence, :data:`WHOLE_SET`.

    ``predicted`` is the policy's action for every demonstration, or None."""
    n = len(train)
    if len(review.row_scores) != n or len(review.flagged_rows) != n:
        raise DemoscrubError(
            f"{train.source}: the review scores {len(review.row_scores)} demonstrations, the set "
            f"has {n}"
        )
    if predicted is not None:
        predicted = np.asarray(predicted, dtype=np.float64)
        if predicted.shape != train.actions.shape:
            raise DemoscrubError(
                f"{train.source}: predictions of shape {predicted.shape} for actions of shape "
                f"{train.actions.shape}"
            )
    if train.episodes is None:
        groups = [(WHOLE_SET, np.arange(n))]
    else:
        episodes = np.asarray(train.episodes)
        _, first, inverse = np.unique(episodes, return_index=True, return_inverse=True)
        inverse = inverse.ravel()
        groups = [
            (str(episodes[start]), np.flatnonzero(inverse == inverse[start]))
            for start in np.sort(first)
        ]
    keys = item_keys(train)
    flagged = np.asarray(review.flagged_rows, dtype=bool)
    series = tuple(
        EpisodeSeries(
            label, rows, tuple(str(keys[r]) for r in rows),
            np.asarray(review.row_scores, dtype=np.float64)[rows], flagged[rows],
            train.states[rows], train.actions[rows],
            None if predicted is None else predicted[rows],
        )
        for label, rows in groups
    )
    summary = (
        f"{len(review.items)} {review.unit}s scored by {review.detector or 'the detector'}; "
        f"r = {review.r_before:.4g} before, {review.r_after:.4g} after Algorithm 1 at alpha "
        f"{review.alpha:g}, which removes {review.n_proposed}; {int(flagged.sum())} frames "
        "flagged"
    )
    return ReviewSeries(
        series, layout_of(train), tuple(train.state_names), tuple(train.action_names), summary
    )


def joint_colours(flagged: np.ndarray) -> np.ndarray:
    """RGB [T, J, 3] of the key joints: by side, all orange on a flagged frame."""
    side = np.array([LEFT_RGB if j.startswith("L") else RIGHT_RGB for j in ARM_JOINTS])
    colours = np.broadcast_to(side, (len(flagged), *side.shape)).copy()
    colours[np.asarray(flagged, dtype=bool)] = FLAGGED_RGB
    return colours.astype(np.uint8)


def bone_strips(states: np.ndarray) -> np.ndarray:
    """The skeleton of each frame as 2-point strips [T, len(BONES), 2, 2] (pixels)."""
    xy = np.asarray(states, dtype=np.float64).reshape(len(states), len(ARM_JOINTS), 2)
    ends = [(ARM_JOINTS.index(a), ARM_JOINTS.index(b)) for a, b, _ in BONES]
    return np.stack([xy[:, [a, b]] for a, b in ends], axis=1)


_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]")


def path_part(name: str) -> str:
    """``name`` as one entity-path segment: characters a path gives meaning to (``/``, spaces,
    quotes...) backslash-escaped, so an odd id or column name stays one segment."""
    text = _UNSAFE.sub(lambda m: "\\" + m.group(0), str(name)) or "_"
    # "." and ".." would read as path navigation.
    return "\\" + text if text in (".", "..") else text


def _rerun():
    """The ``rerun`` module, or a one-line error naming the extra."""
    try:
        import rerun
    except ImportError as exc:
        raise DemoscrubError(
            "demoscrub review --rerun needs the extra demoscrub[rerun] (rerun-sdk is missing): "
            "pip install 'demoscrub[rerun]'"
        ) from exc
    return rerun


def require_rerun() -> None:
    """Raise the one-line error of a missing ``demoscrub[rerun]`` before any work is done."""
    _rerun()


class _Log:
    """What differs between the rerun-sdk releases supported (0.22: ``Scalar``,
    ``TimeSequenceColumn``; 0.23 on: ``Scalars``, ``TimeColumn``), behind one interface."""

    def __init__(self, rr, stream) -> None:
        self.rr, self.stream = rr, stream
        self.modern = hasattr(rr, "Scalars")

    def _index(self, frames):
        frames = np.asarray(frames, dtype=np.int64)
        if self.modern:
            return [self.rr.TimeColumn(TIMELINE, sequence=frames)]
        return [self.rr.TimeSequenceColumn(TIMELINE, frames)]

    def scalars(self, path: str, values: np.ndarray) -> None:
        values = np.asarray(values, dtype=np.float64)
        if self.modern:
            columns = self.rr.Scalars.columns(scalars=values)
        else:
            columns = self.rr.Scalar.columns(scalar=values)
        self.rr.send_columns(path, indexes=self._index(np.arange(len(values))), columns=columns,
                             recording=self.stream)

    def points(self, path: str, xy: np.ndarray, colours: np.ndarray, labels) -> None:
        t, j = xy.shape[:2]
        columns = self.rr.Points2D.columns(
            positions=xy.reshape(t * j, 2), colors=colours.reshape(t * j, 3),
            labels=list(labels) * t,
        ).partition([j] * t)
        self.rr.send_columns(path, indexes=self._index(np.arange(t)), columns=columns,
                             recording=self.stream)

    def strips(self, path: str, strips: np.ndarray, colours) -> None:
        t, s = strips.shape[:2]
        columns = self.rr.LineStrips2D.columns(
            strips=strips.reshape(t * s, *strips.shape[2:]),
            colors=np.tile(np.asarray(colours, dtype=np.uint8), (t, 1)),
        ).partition([s] * t)
        self.rr.send_columns(path, indexes=self._index(np.arange(t)), columns=columns,
                             recording=self.stream)

    def warnings(self, path: str, frames: np.ndarray, texts: list[str]) -> None:
        """One warning entry at each of ``frames``."""
        columns = self.rr.TextLog.columns(text=texts, level=["WARN"] * len(texts))
        self.rr.send_columns(path, indexes=self._index(frames), columns=columns,
                             recording=self.stream)

    def static_text(self, path: str, text: str) -> None:
        self.rr.log(path, self.rr.TextDocument(text), static=True, recording=self.stream)


def _log_episode(log: _Log, series: ReviewSeries, episode: EpisodeSeries) -> None:
    root = f"episodes/{path_part(episode.label)}"
    log.scalars(f"{root}/score", episode.scores)
    log.scalars(f"{root}/flagged", episode.flagged.astype(np.float64))
    flagged = np.flatnonzero(episode.flagged)
    if flagged.size:
        log.warnings(f"{root}/log", flagged, [
            f"flagged: {episode.ids[t]} (score {episode.scores[t]:.4g})" for t in flagged])
    if series.layout != "generic":
        xy = episode.states.reshape(len(episode), len(ARM_JOINTS), 2)
        log.points(f"{root}/key_joints", xy, joint_colours(episode.flagged), ARM_JOINTS)
        log.strips(f"{root}/key_joints/bones", bone_strips(episode.states),
                   [colour for _, _, colour in BONES])
    else:
        for k, name in enumerate(series.state_names):
            log.scalars(f"{root}/state/{path_part(name)}", episode.states[:, k])
    group = "angles" if series.layout == "nao-imitation" else "action"
    for k, name in enumerate(series.action_names):
        short = name.removeprefix("action.") if group == "angles" else name
        base = f"{root}/{group}/{path_part(short)}"
        log.scalars(f"{base}/recorded", episode.actions[:, k])
        if episode.predicted is not None:
            log.scalars(f"{base}/predicted", episode.predicted[:, k])


def write_rrd(series: ReviewSeries, path: str | os.PathLike) -> Path:
    """Log ``series`` to the Rerun file ``path``, atomically (a temporary file beside it,
    renamed onto it once complete: a failed or killed export leaves no partial file)."""
    rr = _rerun()
    path = Path(path)
    with atomic_path(path) as tmp:
        # 0.22 builds a stream with new_recording (its constructor wraps a native one).
        new = getattr(rr, "new_recording", rr.RecordingStream)
        stream = new("demoscrub_review")
        try:
            stream.save(str(tmp))
            log = _Log(rr, stream)
            log.static_text("review", series.summary)
            for episode in series.episodes:
                _log_episode(log, series, episode)
        finally:
            # Disconnecting flushes and closes the file sink, so the rename sees it whole.
            stream.flush()
            stream.disconnect()
    return path


def export(
    train: DemoSet,
    review: ReviewSet,
    predicted: np.ndarray | None,
    path: str | os.PathLike,
) -> ReviewSeries:
    """Write the review of ``train`` to the Rerun file ``path``; return what was written."""
    series = episode_series(train, review, predicted)
    write_rrd(series, path)
    return series
