"""The Nao behaviour-imitation benchmark: training, reference and test sets like the paper's.

A demonstration pairs the detected 2D keypoints of a performer (the state) with the 8 Nao arm
angles a human set by moving the robot's arms to copy the performer (kinesthetic teaching: the
true angles plus the demonstrator's error). Training demonstrations come from ordinary humans of
varied skill, the reference and test sets from a skilled teacher. Misleading demonstrations (the
paper's Fig. 2 d-f) record another behaviour's pose, at least :data:`MIN_MISLEADING_DISTANCE` from
the true angles.

Three recording regimes:

``iid``
    Every demonstration independent: its own behaviour instance, performer body and camera. The
    reference and test sets come from the same distribution as the training set.
``sessions``
    As real recordings are made. A session is one performer, filmed by a few fixed cameras, with
    one demonstrator. An episode is one recording of one behaviour instance: consecutive frames of
    the performer holding or performing it (sway, or the swing of a wave), each frame from one of
    the session's cameras and with its own kinesthetic action, whose error is part shared over the
    episode (how the demonstrator placed the arms) and part new. Each performer has their own way
    of showing each behaviour (a style offset on its mean). Reference and test sets are recorded
    in sessions of their own, with performers found in no other set.
``mocap``
    Real human motion: each behaviour is one motion-capture clip of the humanoid that the
    ``pybullet`` package ships (:mod:`demoscrub.experiments.mocap`: walk, run, jump, punch, kick,
    spinkick and two dances), retargeted to the Nao's arm angles. Recorded in sessions as
    ``sessions`` is (performers' bodies, cameras, demonstrators), but an episode is a run of
    consecutive captures of one clip, about :data:`CAPTURE_INTERVAL` apart, and the reference,
    training and test sets take disjoint time blocks of every clip (:func:`time_blocks`). The
    clips have 25-153 frames each, so the sets reuse each frame under other performers and
    cameras: the 720 training captures of the small benchmark show 245 distinct frames, the
    paper's 7200 show 298, its reference and test sets 80 each.

Misleading demonstrations are drawn as corruption units of the kinds in :data:`ERROR_KINDS`
(``docs/benchmark.md`` describes each): single captures (``glitch``, ``swap``, ``snap``), runs of
consecutive frames of an episode (``wrong-behaviour``, ``mirror``, ``lag``) or whole episodes
(``careless``, ``offset``). Each kind puts its units in a seeded random order; with several kinds
the episodes are first dealt to the kinds, so that units never overlap, and the units are then
taken from the kind with the fewest misleading rows so far until the share of rows is reached.
The sets are nested: the misleading rows of a smaller share are misleading, with the same
corruption, in every larger share. Single captures are taken round-robin over the episodes in
random order, so each episode holds at most one until the share exceeds one per episode (above
1/8 with 8 frames an episode) and then they spread evenly.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd

from demoscrub.atomic import Staging, all_or_nothing
from demoscrub.data.demoset import DemoSet
from demoscrub.data.io import write_demoset
from demoscrub.errors import DemoscrubError
from demoscrub.experiments import mocap
from demoscrub.experiments.behaviours import (
    BEHAVIOUR_NAMES,
    behaviour_motions,
    behaviour_spreads,
    sample_behaviours,
    sample_poses,
)
from demoscrub.experiments.performer import (
    OTHER_SIDE,
    SNAP_KEYPOINTS,
    STATE_NAMES,
    Body,
    observe,
    sample_bodies,
    sample_cameras,
    snap_keypoints,
)
from demoscrub.experiments.views import ONE_IMAGE_KINDS, Views, check_views, film_views, shown
from demoscrub.nao.keypoints import swap_sides
from demoscrub.nao.kinematics import mirror_angles
from demoscrub.nao.limits import HARDWARE_LIMITS, JOINT_NAMES, clip_to

ACTION_NAMES: tuple[str, ...] = tuple(f"action.{name}" for name in JOINT_NAMES)
#: Every regime :func:`generate_benchmark` knows.
REGIMES: tuple[str, ...] = ("iid", "sessions", "mocap")
#: The regimes run when none is named (``both``, the report, the studies); ``mocap`` on request.
DEFAULT_REGIMES: tuple[str, ...] = ("iid", "sessions")
MISLEADING_SHARES: tuple[float, ...] = (0.02, 0.04, 0.08, 0.16, 0.32)
#: Least Euclidean distance (rad, over the 8 angles) of a misleading action from the true pose.
MIN_MISLEADING_DISTANCE = 1.0
#: Rounds of redrawing misleading candidates before a minimum distance counts as unreachable.
MISLEADING_DRAWS = 100

#: The kinds of misleading demonstrations (see docs/benchmark.md); ``glitch`` is the default.
ERROR_KINDS: tuple[str, ...] = (
    "glitch", "wrong-behaviour", "mirror", "lag", "careless", "offset", "swap", "snap"
)
#: Frames (least, most) of one run of ``wrong-behaviour``, ``mirror`` and ``lag``.
RUN_FRAMES = (2, 4)
#: Frames (least, most) from a ``lag`` capture to the later frame whose action it records.
LAG_FRAMES = (2, 3)
#: Per-joint error standard deviation (rad) of a ``careless`` operator.
CARELESS_ERROR_STD = 0.35
#: Size (rad) of an ``offset`` demonstrator's systematic error, on (least, most) joints.
OFFSET_RAD = 0.5
OFFSET_JOINTS = (2, 3)
#: Least distance (px) a ``snap`` keypoint moves: nearer twins are no visible error.
MIN_SNAP_PX = 20.0


@dataclass(frozen=True)
class SetSizes:
    """Demonstrations per set, and performers per set in the ``sessions`` regime."""

    train: int
    reference: int
    test: int
    train_performers: int
    reference_performers: int
    test_performers: int


PAPER_SIZES = SetSizes(7200, 2292, 2214, 10, 3, 3)
SMALL_SIZES = SetSizes(720, 240, 240, 5, 2, 2)

#: Consecutive frames of one recording, and fixed cameras of one session (``sessions`` regime).
FRAMES_PER_EPISODE = 8
CAMERAS_PER_SESSION = 3
#: Share of a behaviour's spread that is the performer's style rather than the instance.
STYLE_SHARE = 0.6
#: Share of the demonstrator's error variance that is shared by the captures of one episode.
SHARED_ERROR_SHARE = 0.5
#: Frames per period of a performer's slow motion (one swing of a wave).
MOTION_PERIOD_FRAMES = 8
#: Seconds between two captures of a ``mocap`` episode (a camera at 15 frames a second).
CAPTURE_INTERVAL = 1 / 15
#: The sets in the time order of their blocks of every clip, with each one's share of the clip:
#: the reference and the test block each border the training block.
MOCAP_BLOCKS: tuple[tuple[str, float], ...] = (("reference", 0.2), ("train", 0.6), ("test", 0.2))


@dataclass(frozen=True)
class Demonstrator:
    """Who moves the robot in kinesthetic teaching: the range (rad) of their per-joint error
    standard deviation; each session (``sessions``) or demonstration (``iid``) draws one value."""

    name: str
    joint_error: tuple[float, float]


ORDINARY_HUMAN = Demonstrator("ordinary human", (0.04, 0.12))
TEACHER = Demonstrator("teacher", (0.02, 0.04))


Rng = np.random.Generator
#: ``(n, rng) -> (behaviour [n], angles [n, 8])``: how a misleading demonstrator picks poses.
PoseDraw = Callable[[int, Rng], tuple[np.ndarray, np.ndarray]]


def generated_poses(n: int, rng: Rng) -> tuple[np.ndarray, np.ndarray]:
    """``n`` poses of behaviours drawn with the behaviours' frequencies."""
    behaviour = sample_behaviours(n, rng)
    return behaviour, sample_poses(behaviour, rng)


@dataclass(frozen=True)
class PosePool:
    """Poses to draw from uniformly, with their behaviour codes: the captured poses of a
    ``mocap`` recording, so that a wrong behaviour is another clip's real pose."""

    behaviour: np.ndarray
    angles: np.ndarray

    def __call__(self, n: int, rng: Rng) -> tuple[np.ndarray, np.ndarray]:
        rows = rng.integers(len(self.angles), size=n)
        return self.behaviour[rows], self.angles[rows]


@dataclass
class Recording:
    """What was shown and seen, before the demonstrator records actions: one row per capture.

    ``behaviour`` codes index ``behaviour_names``; ``frame`` is the motion-capture frame of each
    capture in its clip (``mocap``); ``draw_poses`` gives the poses misleading demonstrators
    record instead; ``body`` is the performer's body of each capture.
    """

    true_angles: np.ndarray
    behaviour: np.ndarray
    episode: np.ndarray
    states: np.ndarray
    error_std: np.ndarray
    performer: np.ndarray | None = None
    behaviour_names: tuple[str, ...] = BEHAVIOUR_NAMES
    frame: np.ndarray | None = None
    draw_poses: PoseDraw = generated_poses
    body: Body | None = None


@dataclass
class NaoBenchmark:
    """The generated sets: clean and corrupted training sets, labels, reference and test sets.

    ``labels[share]`` has one row per training demonstration of ``corrupted[share]``: ``id``,
    ``misleading`` (0/1; a wrong state with a correct action is misleading too), ``kind`` (its
    error kind, ``""`` when clean), ``angle_error`` (Euclidean distance, rad, between the recorded
    and the true angles) and ``state_error`` (Euclidean distance, px over the 12 coordinates,
    between the recorded and the clean state). ``truth`` holds the true angles of the training
    demonstrations; ``errors`` the error kinds drawn.
    """

    clean: DemoSet
    corrupted: dict[float, DemoSet]
    labels: dict[float, pd.DataFrame]
    reference: DemoSet
    test: DemoSet
    regime: str
    seed: int
    truth: np.ndarray = field(repr=False)
    errors: tuple[str, ...] = ("glitch",)
    views: int = 1
    per_view: bool = False


def kinesthetic_actions(
    true_angles: np.ndarray,
    error_std: np.ndarray,
    episode: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """Angles a demonstrator records for ``true_angles`` ``[n, 8]``, inside the hardware limits.

    The error of each capture is ``error_std`` ``[n]`` times a standard normal, of which the share
    :data:`SHARED_ERROR_SHARE` of the variance is common to the captures of one ``episode``.
    """
    codes, index = np.unique(episode, return_inverse=True)
    shared = rng.standard_normal((len(codes), true_angles.shape[1]))[index]
    own = rng.standard_normal(true_angles.shape)
    error = math.sqrt(SHARED_ERROR_SHARE) * shared + math.sqrt(1 - SHARED_ERROR_SHARE) * own
    return clip_to(true_angles + error_std[:, None] * error, HARDWARE_LIMITS)


def misleading_order(episode: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """All row indices in the order they turn misleading: one capture of every episode (episodes
    in random order) before a second capture of any, and so on."""
    codes, index = np.unique(episode, return_inverse=True)
    shuffled = rng.permutation(len(episode))
    by_episode = shuffled[np.argsort(index[shuffled], kind="stable")]
    counts = np.bincount(index)
    rank = np.empty(len(episode), dtype=int)
    rank[by_episode] = np.arange(len(episode)) - np.repeat(np.cumsum(counts) - counts, counts)
    priority = rng.permutation(len(codes))[index]
    return np.lexsort((priority, rank))


def misleading_actions(
    true_angles: np.ndarray,
    behaviour: np.ndarray,
    error_std: np.ndarray,
    rng: np.random.Generator,
    min_distance: float = MIN_MISLEADING_DISTANCE,
    run: np.ndarray | None = None,
    draw_poses: PoseDraw = generated_poses,
) -> np.ndarray:
    """Recorded angles ``[n, 8]`` of another behaviour's pose for each row, each at least
    ``min_distance`` (Euclidean, rad) from its true angles after the demonstrator's error.

    The rows of one ``run`` ``[n]`` (every row its own run by default) record one pose, with
    the demonstrator's error shared as within an episode. Candidates come from ``draw_poses``
    (by default generated behaviours, with their frequencies) and are redrawn, a run at a time,
    until every row of the run qualifies.
    """
    _, index = np.unique(np.arange(len(true_angles)) if run is None else run, return_inverse=True)
    recorded = np.empty_like(true_angles)
    todo = np.arange(index.max() + 1 if len(index) else 0)
    for _ in range(MISLEADING_DRAWS):
        rows = np.flatnonzero(np.isin(index, todo))
        which = np.searchsorted(todo, index[rows])
        other, poses = draw_poses(len(todo), rng)
        candidate = kinesthetic_actions(poses[which], error_std[rows], index[rows], rng)
        distance = np.linalg.norm(candidate - true_angles[rows], axis=1)
        bad = (other[which] == behaviour[rows]) | (distance < min_distance)
        run_bad = np.bincount(which, weights=bad, minlength=len(todo)) > 0
        recorded[rows[~run_bad[which]]] = candidate[~run_bad[which]]
        todo = todo[run_bad]
        if not len(todo):
            return recorded
    raise DemoscrubError(
        f"no pose of another behaviour lies {min_distance} rad from the pose of row "
        f"{np.flatnonzero(index == todo[0])[0]} in {MISLEADING_DRAWS} draws; use a smaller "
        "minimum distance"
    )


def record_iid(n: int, demonstrator: Demonstrator, rng: np.random.Generator) -> Recording:
    """``n`` independent captures: behaviour, pose, body, camera and skill drawn for each."""
    behaviour = sample_behaviours(n, rng)
    angles = sample_poses(behaviour, rng)
    body = sample_bodies(n, rng)
    states = observe(angles, body, sample_cameras(n, rng), rng)
    error_std = rng.uniform(*demonstrator.joint_error, size=n)
    return Recording(angles, behaviour, np.arange(n), states, error_std, body=body)


def record_sessions(
    n: int, performers: int, demonstrator: Demonstrator, rng: np.random.Generator
) -> Recording:
    """``n`` captures recorded in one session per performer (see the module docstring)."""
    episodes = math.ceil(n / FRAMES_PER_EPISODE)
    episode = np.repeat(np.arange(episodes), FRAMES_PER_EPISODE)[:n]
    frame = np.tile(np.arange(FRAMES_PER_EPISODE), episodes)[:n]
    episode_performer = rng.permutation(np.arange(episodes) % performers)
    performer = episode_performer[episode]

    episode_behaviour = sample_behaviours(episodes, rng)
    spread = behaviour_spreads()
    style = STYLE_SHARE * spread[None] * rng.standard_normal((performers, *spread.shape))
    instance = sample_poses(
        episode_behaviour,
        rng,
        style=style[episode_performer, episode_behaviour],
        spread_scale=math.sqrt(1 - STYLE_SHARE**2),
    )
    phase = rng.uniform(0, 2 * np.pi, size=(episodes, instance.shape[1]))
    motion = behaviour_motions()[episode_behaviour][episode] * np.sin(
        2 * np.pi * frame[:, None] / MOTION_PERIOD_FRAMES + phase[episode]
    )
    angles = clip_to(instance[episode] + motion, HARDWARE_LIMITS)
    states, error_std, body = _film_sessions(angles, performer, performers, demonstrator, rng)
    return Recording(angles, episode_behaviour[episode], episode, states, error_std, performer,
                     body=body)


def _film_sessions(angles: np.ndarray, performer: np.ndarray, performers: int,
                   demonstrator: Demonstrator, rng: Rng) -> tuple[np.ndarray, np.ndarray, Body]:
    """States, error standard deviations and bodies of captures ``angles`` shown by
    ``performer``: a body, :data:`CAMERAS_PER_SESSION` fixed cameras and a demonstrator's skill
    per session."""
    body = sample_bodies(performers, rng).take(performer)
    cameras = sample_cameras(performers * CAMERAS_PER_SESSION, rng)
    view = rng.integers(CAMERAS_PER_SESSION, size=len(angles))
    states = observe(angles, body, cameras.take(performer * CAMERAS_PER_SESSION + view), rng)
    error_std = rng.uniform(*demonstrator.joint_error, size=performers)[performer]
    return states, error_std, body


def episode_span(step: int) -> int:
    """Motion-capture frames from the first to the last capture of an episode, both included."""
    return (FRAMES_PER_EPISODE - 1) * step + 1


def capture_step(clip: mocap.Clip) -> int:
    """Motion-capture frames between two captures: about :data:`CAPTURE_INTERVAL`, fewer where
    the clip is too short for an episode in the block of each set."""
    step = max(1, round(CAPTURE_INTERVAL / clip.frame_duration))
    while step > 1 and len(MOCAP_BLOCKS) * episode_span(step) > len(clip):
        step -= 1
    if len(MOCAP_BLOCKS) * episode_span(step) > len(clip):
        raise DemoscrubError(f"motion clip {clip.name} has {len(clip)} frames, too few for an "
                             f"episode of {FRAMES_PER_EPISODE} in each of the "
                             f"{len(MOCAP_BLOCKS)} sets")
    return step


def time_blocks(frames: int, step: int) -> dict[str, tuple[int, int]]:
    """Per set, the frames (start, stop) of a clip of ``frames`` frames that it records: blocks
    one after the other in the order of :data:`MOCAP_BLOCKS`, each about its share and at least
    one episode long, the training set taking the rest."""
    span = episode_span(step)
    length = {part: max(span, round(share * frames)) for part, share in MOCAP_BLOCKS
              if part != "train"}
    length["train"] = frames - sum(length.values())
    if length["train"] < span:
        raise DemoscrubError(f"{frames} frames are too few for a block of {span} frames per set")
    stops = np.cumsum([length[part] for part, _ in MOCAP_BLOCKS])
    return {part: (int(stop - length[part]), int(stop))
            for (part, _), stop in zip(MOCAP_BLOCKS, stops, strict=True)}


def record_mocap(
    n: int,
    performers: int,
    demonstrator: Demonstrator,
    rng: Rng,
    clips: Sequence[mocap.Clip],
    part: str,
) -> Recording:
    """``n`` captures of the motion-capture ``clips`` shown by ``performers``, in the time block
    of every clip that the set ``part`` (one of :data:`MOCAP_BLOCKS`) records.

    An episode is :data:`FRAMES_PER_EPISODE` captures, :func:`capture_step` frames apart, of one
    clip (the clips take turns, episodes in random order), starting anywhere in the block; bodies,
    cameras and demonstrators are those of ``sessions``. A misleading demonstrator who shows
    another behaviour records another clip's captured pose.
    """
    parts = [name for name, _ in MOCAP_BLOCKS]
    if part not in parts:
        raise DemoscrubError(f"unknown set {part!r}; expected one of {', '.join(parts)}")
    episodes = math.ceil(n / FRAMES_PER_EPISODE)
    episode = np.repeat(np.arange(episodes), FRAMES_PER_EPISODE)[:n]
    frame = np.tile(np.arange(FRAMES_PER_EPISODE), episodes)[:n]
    episode_performer = rng.permutation(np.arange(episodes) % performers)
    performer = episode_performer[episode]

    episode_clip = rng.permutation(np.arange(episodes) % len(clips))
    steps = np.array([capture_step(clip) for clip in clips])
    blocks = np.array([time_blocks(len(clip), step)[part]
                       for clip, step in zip(clips, steps, strict=True)])
    last_start = blocks[:, 1] - np.array([episode_span(step) for step in steps])
    start = rng.integers(blocks[episode_clip, 0], last_start[episode_clip] + 1)
    clip = episode_clip[episode]
    source = start[episode] + frame * steps[clip]
    first_frame = np.cumsum([0, *(len(c) for c in clips[:-1])])
    angles = np.concatenate([mocap.nao_poses(c) for c in clips])[first_frame[clip] + source]
    states, error_std, body = _film_sessions(angles, performer, performers, demonstrator, rng)
    return Recording(angles, clip, episode, states, error_std, performer,
                     behaviour_names=tuple(c.name for c in clips), frame=source,
                     draw_poses=PosePool(clip, angles), body=body)


def check_errors(errors: Sequence[str], regime: str) -> tuple[str, ...]:
    """The error kinds ``errors`` for ``regime``, each once, in the order of :data:`ERROR_KINDS`.

    Raises a :class:`DemoscrubError` for an unknown kind, for none, and for ``lag`` in ``iid``.
    """
    errors = (errors,) if isinstance(errors, str) else tuple(errors)
    unknown = [kind for kind in errors if kind not in ERROR_KINDS]
    if unknown or not errors:
        got = f"unknown error kind {unknown[0]!r}" if unknown else "no error kind"
        raise DemoscrubError(f"{got}; expected one or more of {', '.join(ERROR_KINDS)}")
    if "lag" in errors and regime == "iid":
        raise DemoscrubError(
            f"error kind 'lag' needs the sessions regime: in {regime!r} every demonstration is "
            "a recording of its own, with no later frame to lag behind"
        )
    return tuple(kind for kind in ERROR_KINDS if kind in errors)


@dataclass(frozen=True)
class _Corruption:
    """The misleading training demonstrations of every share, in the order they turn misleading.

    ``rows`` ``[m]`` index the training set; ``kind`` ``[m]``, ``actions`` ``[m, 8]`` and
    ``states`` ``[m, 12]`` are what they record; ``unit_ends`` ``[u]`` are the row counts at the
    end of each corruption unit.
    """

    rows: np.ndarray
    kind: np.ndarray
    actions: np.ndarray
    states: np.ndarray
    unit_ends: np.ndarray

    def prefix(self, rows: int) -> int:
        """Length of the shortest run of whole units from the start with ``rows`` rows or more."""
        return int(self.unit_ends[np.searchsorted(self.unit_ends, rows)]) if rows > 0 else 0


def _frames(episode: np.ndarray) -> np.ndarray:
    """Position of each row among the rows of its episode, in row order."""
    _, index = np.unique(episode, return_inverse=True)
    counts = np.bincount(index)
    frame = np.empty(len(episode), dtype=int)
    frame[np.argsort(index, kind="stable")] = (
        np.arange(len(episode)) - np.repeat(np.cumsum(counts) - counts, counts)
    )
    return frame


def _split(rows: np.ndarray, group: np.ndarray) -> list[np.ndarray]:
    """``rows`` split by ``group`` codes 0..g-1, each part in row order."""
    return np.split(rows[np.argsort(group, kind="stable")], np.cumsum(np.bincount(group))[:-1])


def _episode_units(rows: np.ndarray, train: Recording) -> list[np.ndarray]:
    """The whole episodes among ``rows``, in the order of their codes."""
    return _split(rows, np.unique(train.episode[rows], return_inverse=True)[1])


def _single_units(rows: np.ndarray, train: Recording, clean: np.ndarray,
                  rng: Rng) -> list[np.ndarray]:
    return np.split(rows[misleading_order(train.episode[rows], rng)], len(rows))


def _run_units(rows: np.ndarray, train: Recording, clean: np.ndarray,
               rng: Rng) -> list[np.ndarray]:
    """Runs of :data:`RUN_FRAMES` consecutive frames that partition each episode's ``rows``, one
    run of every episode (episodes in random order) before a second run of any."""
    _, index = np.unique(train.episode[rows], return_inverse=True)
    frame = _frames(train.episode[rows])
    low, high = RUN_FRAMES
    lengths = rng.integers(low, high + 1, size=(index.max() + 1, frame.max() // low + 1))
    run_in_episode = (frame[:, None] >= np.cumsum(lengths, axis=1)[index]).sum(axis=1)
    codes, run = np.unique(index * lengths.shape[1] + run_in_episode, return_inverse=True)
    units = _split(rows, run)
    return [units[i] for i in misleading_order(codes // lengths.shape[1], rng)]


def _mirror_units(rows: np.ndarray, train: Recording, clean: np.ndarray,
                  rng: Rng) -> list[np.ndarray]:
    # Mirroring a symmetric pose changes little: the runs it moves far from the truth come first.
    units = _run_units(rows, train, clean, rng)
    far_row = (np.linalg.norm(mirror_angles(clean) - train.true_angles, axis=1)
               >= MIN_MISLEADING_DISTANCE)
    far = [bool(far_row[u].all()) for u in units]
    return ([u for u, f in zip(units, far, strict=True) if f]
            + [u for u, f in zip(units, far, strict=True) if not f])


def _lag_units(rows: np.ndarray, train: Recording, clean: np.ndarray,
               rng: Rng) -> list[np.ndarray]:
    # The frames of an episode are consecutive rows: a frame's later frames are the next rows.
    later = np.minimum(rows + LAG_FRAMES[1], len(train.episode) - 1)
    has_later = (rows + LAG_FRAMES[1] < len(train.episode)) & (
        train.episode[later] == train.episode[rows])
    return _run_units(rows[has_later], train, clean, rng)


def _careless_units(rows: np.ndarray, train: Recording, clean: np.ndarray,
                    rng: Rng) -> list[np.ndarray]:
    units = _episode_units(rows, train)
    return [units[i] for i in rng.permutation(len(units))]


def _offset_units(rows: np.ndarray, train: Recording, clean: np.ndarray,
                  rng: Rng) -> list[np.ndarray]:
    """Whole episodes, all of one performer's (in random order) before another's; in ``iid`` one
    offset demonstrator records all the rows."""
    units = _episode_units(rows, train)
    first = np.array([u[0] for u in units])
    performer = (np.zeros(len(first), dtype=int) if train.performer is None
                 else np.unique(train.performer[first], return_inverse=True)[1])
    order = np.lexsort((rng.permutation(len(units)),
                        rng.permutation(performer.max() + 1)[performer]))
    return [units[i] for i in order]


def _snap_distances(states: np.ndarray) -> np.ndarray:
    """Distance (px) ``[n, 4]`` from each of SNAP_KEYPOINTS to its twin on the other arm."""
    points = states.reshape(len(states), -1, 2)
    twins = [OTHER_SIDE[k] for k in SNAP_KEYPOINTS]
    return np.linalg.norm(points[:, list(SNAP_KEYPOINTS)] - points[:, twins], axis=2)


def _snap_units(rows: np.ndarray, train: Recording, clean: np.ndarray,
                rng: Rng) -> list[np.ndarray]:
    movable = (_snap_distances(train.states[rows]) >= MIN_SNAP_PX).any(axis=1)
    return _single_units(rows[movable], train, clean, rng)


Recorded = tuple[np.ndarray, np.ndarray]


def _record_glitch(rows: np.ndarray, unit: np.ndarray, train: Recording, clean: np.ndarray,
                   rng: Rng) -> Recorded:
    return misleading_actions(train.true_angles[rows], train.behaviour[rows],
                              train.error_std[rows], rng, draw_poses=train.draw_poses
                              ), train.states[rows]


def _record_wrong_behaviour(rows: np.ndarray, unit: np.ndarray, train: Recording,
                            clean: np.ndarray, rng: Rng) -> Recorded:
    return misleading_actions(train.true_angles[rows], train.behaviour[rows],
                              train.error_std[rows], rng, run=unit, draw_poses=train.draw_poses
                              ), train.states[rows]


def _record_mirror(rows: np.ndarray, unit: np.ndarray, train: Recording, clean: np.ndarray,
                   rng: Rng) -> Recorded:
    return mirror_angles(clean[rows]), train.states[rows]


def _record_lag(rows: np.ndarray, unit: np.ndarray, train: Recording, clean: np.ndarray,
                rng: Rng) -> Recorded:
    delay = rng.integers(LAG_FRAMES[0], LAG_FRAMES[1] + 1, size=unit.max() + 1)[unit]
    return clean[rows + delay], train.states[rows]


def _record_careless(rows: np.ndarray, unit: np.ndarray, train: Recording, clean: np.ndarray,
                     rng: Rng) -> Recorded:
    return kinesthetic_actions(train.true_angles[rows], np.full(len(rows), CARELESS_ERROR_STD),
                               train.episode[rows], rng), train.states[rows]


def _record_offset(rows: np.ndarray, unit: np.ndarray, train: Recording, clean: np.ndarray,
                   rng: Rng) -> Recorded:
    group = (np.zeros(len(rows), dtype=int) if train.performer is None
             else np.unique(train.performer[rows], return_inverse=True)[1])
    offset = np.zeros((group.max() + 1, len(JOINT_NAMES)))
    for demonstrator in offset:
        joints = rng.choice(len(JOINT_NAMES), replace=False,
                            size=rng.integers(OFFSET_JOINTS[0], OFFSET_JOINTS[1] + 1))
        demonstrator[joints] = OFFSET_RAD * rng.choice([-1.0, 1.0], size=len(joints))
    return clip_to(clean[rows] + offset[group], HARDWARE_LIMITS), train.states[rows]


def _record_swap(rows: np.ndarray, unit: np.ndarray, train: Recording, clean: np.ndarray,
                 rng: Rng) -> Recorded:
    return clean[rows], swap_sides(train.states[rows])


def _record_snap(rows: np.ndarray, unit: np.ndarray, train: Recording, clean: np.ndarray,
                 rng: Rng) -> Recorded:
    choice = rng.random((len(rows), len(SNAP_KEYPOINTS)))
    choice[_snap_distances(train.states[rows]) < MIN_SNAP_PX] = -1.0
    keypoint = np.asarray(SNAP_KEYPOINTS)[choice.argmax(axis=1)]
    return clean[rows], snap_keypoints(train.states[rows], keypoint, rng)


Units = Callable[[np.ndarray, Recording, np.ndarray, Rng], list[np.ndarray]]
Record = Callable[[np.ndarray, np.ndarray, Recording, np.ndarray, Rng], Recorded]

#: Per error kind: its units among the rows it is dealt (in the order they turn misleading), and
#: what the rows of its taken units record (actions, states); ``unit`` numbers each row's unit.
_KINDS: dict[str, tuple[Units, Record]] = {
    "glitch": (_single_units, _record_glitch),
    "wrong-behaviour": (_run_units, _record_wrong_behaviour),
    "mirror": (_mirror_units, _record_mirror),
    "lag": (_lag_units, _record_lag),
    "careless": (_careless_units, _record_careless),
    "offset": (_offset_units, _record_offset),
    "swap": (_single_units, _record_swap),
    "snap": (_snap_units, _record_snap),
}


def _corrupt(train: Recording, clean_actions: np.ndarray, errors: tuple[str, ...], count: int,
             rng: Rng) -> _Corruption:
    """Misleading demonstrations of the kinds ``errors`` (checked), whole units until ``count``
    rows or more.

    With several kinds the episodes are dealt to the kinds first (in random order, round-robin),
    so that no two units share a row; then the next unit always comes from the kind with the
    fewest misleading rows so far (ties in the order of :data:`ERROR_KINDS`), which keeps the
    kinds' shares of the misleading rows about equal whatever the sizes of their units.
    """
    _, index = np.unique(train.episode, return_inverse=True)
    owner = np.zeros(index.max() + 1, dtype=int)
    if len(errors) > 1:
        owner[rng.permutation(len(owner))] = np.arange(len(owner)) % len(errors)
    units = [_KINDS[kind][0](np.flatnonzero(owner[index] == k), train, clean_actions, rng)
             for k, kind in enumerate(errors)]
    taken: list[list[np.ndarray]] = [[] for _ in errors]
    rows_taken = [0] * len(errors)
    dealt = []  # (kind, unit size) of each unit taken, in the order taken
    while sum(rows_taken) < count:
        live = [k for k in range(len(errors)) if len(taken[k]) < len(units[k])]
        if not live:
            raise DemoscrubError(
                f"error kinds {', '.join(errors)} have units for only {sum(rows_taken)} of the "
                f"{count} training demonstrations asked for; mix in more kinds"
            )
        k = min(live, key=lambda k: (rows_taken[k], k))
        taken[k].append(units[k][len(taken[k])])
        rows_taken[k] += len(taken[k][-1])
        dealt.append((k, len(taken[k][-1])))
    recorded = {}
    for k, kind in enumerate(errors):
        if taken[k]:
            rows = np.concatenate(taken[k])
            unit = np.repeat(np.arange(len(taken[k])), [len(u) for u in taken[k]])
            recorded[k] = (rows, *_KINDS[kind][1](rows, unit, train, clean_actions, rng))
    # Each kind recorded its units in the order taken: interleave them back in that order.
    cursor, parts = [0] * len(errors), []
    for k, size in dealt:
        parts.append((k, slice(cursor[k], cursor[k] + size)))
        cursor[k] += size
    rows, actions, states = (np.concatenate([recorded[k][j][part] for k, part in parts])
                             for j in range(3))
    kind = np.concatenate([np.full(part.stop - part.start, errors[k]) for k, part in parts])
    ends = np.cumsum([size for _, size in dealt])
    return _Corruption(rows, kind, actions, states, ends)


def _demoset(prefix: str, recording: Recording, actions: np.ndarray, regime: str) -> DemoSet:
    n = len(actions)
    extra = {"behaviour": np.asarray(recording.behaviour_names)[recording.behaviour]}
    if recording.performer is not None:
        extra["performer"] = np.char.add(f"{prefix}-p", recording.performer.astype(str))
    if recording.frame is not None:
        extra["frame"] = recording.frame
    return DemoSet(
        states=recording.states,
        actions=actions,
        state_names=list(STATE_NAMES),
        action_names=list(ACTION_NAMES),
        ids=np.array([f"{prefix}-{i:05d}" for i in range(n)]),
        episodes=np.array([f"{prefix}-e{e:04d}" for e in recording.episode]),
        extra=pd.DataFrame(extra),
        source=f"<nao-imitation {regime} {prefix}>",
    )


def _repeated(recording: Recording, views: Views, states: np.ndarray) -> Recording:
    """``recording`` with a row per view, showing ``states``; ``frame`` is the moment's
    motion-capture frame, or its position in its episode."""
    frame = recording.frame if recording.frame is not None else _frames(recording.episode)
    m = views.moment
    return replace(
        recording, true_angles=recording.true_angles[m], behaviour=recording.behaviour[m],
        episode=recording.episode[m], states=states, error_std=recording.error_std[m],
        performer=None if recording.performer is None else recording.performer[m],
        frame=frame[m], body=None,
    )


def _viewed_demoset(prefix: str, recording: Recording, actions: np.ndarray, regime: str,
                    filmed: dict[str, Views]) -> DemoSet:
    """The clean set of ``recording``, with every view of a moment when ``filmed`` has them."""
    if not filmed:
        return _demoset(prefix, recording, actions, regime)
    v = filmed[prefix]
    return _demoset(prefix, _repeated(recording, v, v.of(recording.states)), actions[v.moment],
                    regime)


def generate_benchmark(
    regime: str = "iid",
    small: bool = False,
    seed: int = 0,
    errors: Sequence[str] = ("glitch",),
    views: int = 1,
    per_view: bool = False,
) -> NaoBenchmark:
    """Generate the clean and corrupted training sets, the reference and the test set.

    Parameters
    ----------
    regime
        One of :data:`REGIMES` (see the module docstring); ``"mocap"`` reads the motion clips of
        the installed ``pybullet`` package.
    small
        Sizes of :data:`SMALL_SIZES` instead of the paper's :data:`PAPER_SIZES`.
    seed
        Seed of every random choice; the same seed gives the same benchmark.
    errors
        Kinds of misleading demonstrations, from :data:`ERROR_KINDS`, mixed in about equal
        shares; ``lag`` needs episodes of consecutive frames (``sessions``, ``mocap``).
    views
        Camera views of each moment (:mod:`demoscrub.experiments.views`): the sets' sizes and
        misleading shares count moments, each of ``views`` rows; with more than one view every
        set has a ``frame`` column (the moment's position in its episode, or its motion-capture
        frame), and a one-image error is in one view only.
    per_view
        With several views and only one-image kinds (``glitch``, ``swap``, ``snap``): the errors
        fall on views, not moments, so the misleading shares count rows and a moment can have
        several wrong views (as multi-camera recordings whose single images err).
    """
    if regime not in REGIMES:
        raise DemoscrubError(f"unknown regime {regime!r}; expected one of {', '.join(REGIMES)}")
    errors = check_errors(errors, regime)
    views = check_views(views)
    sizes = SMALL_SIZES if small else PAPER_SIZES
    train_rng, reference_rng, test_rng, misleading_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4)
    )
    if regime == "iid":
        train = record_iid(sizes.train, ORDINARY_HUMAN, train_rng)
        reference = record_iid(sizes.reference, TEACHER, reference_rng)
        test = record_iid(sizes.test, TEACHER, test_rng)
    elif regime == "mocap":
        clips = mocap.read_clips()
        train, reference, test = (
            record_mocap(n, performers, who, rng, clips, part)
            for n, performers, who, rng, part in (
                (sizes.train, sizes.train_performers, ORDINARY_HUMAN, train_rng, "train"),
                (sizes.reference, sizes.reference_performers, TEACHER, reference_rng, "reference"),
                (sizes.test, sizes.test_performers, TEACHER, test_rng, "test"),
            )
        )
    else:
        train = record_sessions(sizes.train, sizes.train_performers, ORDINARY_HUMAN, train_rng)
        reference = record_sessions(
            sizes.reference, sizes.reference_performers, TEACHER, reference_rng
        )
        test = record_sessions(sizes.test, sizes.test_performers, TEACHER, test_rng)

    clean_actions = kinesthetic_actions(
        train.true_angles, train.error_std, train.episode, train_rng
    )
    filmed = {}
    if views > 1:
        views_rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(5)[4])
        filmed = {name: film_views(rec.true_angles, rec.body, rec.performer, views, views_rng)
                  for name, rec in (("train", train), ("ref", reference), ("test", test))}
    clean = _viewed_demoset("train", train, clean_actions, regime, filmed)
    target, target_clean = train, clean_actions  # what the errors fall on: moments or views
    if per_view:
        check_per_view(errors, views)
        v = filmed["train"]
        target, target_clean = _repeated(train, v, v.of(train.states)), clean_actions[v.moment]
    n = len(target_clean)
    corruption = _corrupt(target, target_clean, errors, round(max(MISLEADING_SHARES) * n),
                          misleading_rng)
    corrupted, labels = {}, {}
    for share in MISLEADING_SHARES:
        taken = slice(corruption.prefix(round(share * n)))
        rows = corruption.rows[taken]
        actions, states = target_clean.copy(), target.states.copy()
        actions[rows], states[rows] = corruption.actions[taken], corruption.states[taken]
        misleading = np.zeros(n, dtype=int)
        misleading[rows] = 1
        kind = np.full(n, "", dtype=object)
        kind[rows] = corruption.kind[taken]
        truth, clean_states = target.true_angles, target.states
        if filmed and not per_view:
            v = filmed["train"]
            show = shown(v, kind)
            misleading = misleading[v.moment] * show
            kind = np.where(misleading == 1, kind[v.moment], "").astype(object)
            actions = np.where(show[:, None], actions[v.moment], clean_actions[v.moment])
            states = v.of(states)
            truth, clean_states = train.true_angles[v.moment], v.of(train.states)
            corrupted[share] = _demoset("train", _repeated(train, v, states), actions, regime)
        else:
            corrupted[share] = _demoset("train", replace(target, states=states), actions, regime)
        labels[share] = pd.DataFrame({
            "id": corrupted[share].ids,
            "misleading": misleading,
            "kind": kind,
            "angle_error": np.linalg.norm(actions - truth, axis=1),
            "state_error": np.linalg.norm(states - clean_states, axis=1),
        })
    return NaoBenchmark(
        clean=clean,
        corrupted=corrupted,
        labels=labels,
        reference=_viewed_demoset(
            "ref", reference,
            kinesthetic_actions(reference.true_angles, reference.error_std, reference.episode,
                                reference_rng),
            regime, filmed,
        ),
        test=_viewed_demoset(
            "test", test,
            kinesthetic_actions(test.true_angles, test.error_std, test.episode, test_rng),
            regime, filmed,
        ),
        regime=regime,
        seed=seed,
        truth=train.true_angles[filmed["train"].moment] if filmed else train.true_angles,
        errors=errors,
        views=views,
        per_view=per_view,
    )


def check_per_view(errors: Sequence[str], views: int) -> None:
    """Refuse errors on single views where a moment has one view, or of a kind the whole moment
    shares."""
    if views < 2:
        raise DemoscrubError(f"errors on single views need several views of a moment, got {views}")
    shared = [kind for kind in errors if kind not in ONE_IMAGE_KINDS]
    if shared:
        raise DemoscrubError(
            f"error kind {shared[0]!r} is shared by every view of a moment; errors on single "
            f"views are of the one-image kinds {', '.join(sorted(ONE_IMAGE_KINDS))}"
        )


def share_tag(share: float) -> str:
    """File-name tag of a misleading share: 0.02 -> ``"02"``."""
    return f"{round(share * 100):02d}"


def benchmark_metadata(bench: NaoBenchmark) -> dict:
    """What a benchmark folder holds and how it was made, for its ``benchmark.json``."""
    return {
        "task": "nao-imitation",
        "regime": bench.regime,
        "seed": bench.seed,
        "sizes": {"train": len(bench.clean), "reference": len(bench.reference),
                  "test": len(bench.test)},
        "misleading_shares": list(MISLEADING_SHARES),
        "misleading_counts": {share_tag(s): int(frame["misleading"].sum())
                              for s, frame in bench.labels.items()},
        "errors": list(bench.errors),
        "views": bench.views,
        "per_view": bench.per_view,
        "misleading_counts_by_kind": {
            share_tag(s): {kind: int((frame["kind"] == kind).sum()) for kind in bench.errors}
            for s, frame in bench.labels.items()
        },
        "error_settings": {
            "min_misleading_distance_rad": MIN_MISLEADING_DISTANCE,
            "run_frames": list(RUN_FRAMES),
            "lag_frames": list(LAG_FRAMES),
            "careless_error_std_rad": CARELESS_ERROR_STD,
            "offset_rad": OFFSET_RAD,
            "offset_joints": list(OFFSET_JOINTS),
            "min_snap_px": MIN_SNAP_PX,
        },
        "min_misleading_distance_rad": MIN_MISLEADING_DISTANCE,
        "state_columns": list(STATE_NAMES),
        "action_columns": list(ACTION_NAMES),
        "state_units": "pixels of a 640x480 image, x right, y down",
        "action_units": "radians, Nao joint angles inside the hardware limits",
        "demonstrators": {d.name: {"joint_error_std_rad": list(d.joint_error)}
                          for d in (ORDINARY_HUMAN, TEACHER)},
        "frames_per_episode": 1 if bench.regime == "iid" else FRAMES_PER_EPISODE,
        "behaviours": list(mocap.CLIPS if bench.regime == "mocap" else BEHAVIOUR_NAMES),
        **({"motion_capture": {
            "source": "pybullet_data/data/motions/humanoid3d_<behaviour>.txt of the pybullet "
                      "package (DeepMimic humanoid clips)",
            "pybullet": mocap.data_version(),
            "capture_interval_s": CAPTURE_INTERVAL,
            "blocks_in_time_order": dict(MOCAP_BLOCKS),
        }} if bench.regime == "mocap" else {}),
    }


README = """# Nao behaviour-imitation benchmark ({regime}, seed {seed})

Generated by `demoscrub benchmark nao-imitation`; see docs/benchmark.md for the model.

- `train_clean.csv`: {train} training demonstrations by ordinary humans (kinesthetic teaching).
- `train_XX.csv`: the same demonstrations with XX % of them misleading, of the error kinds below;
  `labels_XX.csv`: per demonstration `id`, `misleading` (0/1), `kind` (the error kind, empty when
  clean), `angle_error` (rad, Euclidean distance of the recorded from the true 8 angles) and
  `state_error` (px, Euclidean distance of the recorded from the clean keypoints).
- `reference.csv` ({reference}) and `test.csv` ({test}): demonstrations by the teacher.
- Columns: `id`, `episode`, `state.*` (keypoint pixels), `action.*` (Nao angles, rad),
  `behaviour` (the behaviour the performer shows){performer}.
- `benchmark.json`: sizes, counts (per error kind too) and generation settings.{motion}{views}

Error kinds, in about equal shares of the misleading demonstrations:
{errors}
"""

MOCAP_README = """
- Motion: real human motion capture, the DeepMimic humanoid clips of the pybullet package
  (`pybullet_data/data/motions/humanoid3d_<behaviour>.txt`), retargeted to the Nao's arms; the
  training, reference and test sets show disjoint time blocks of every clip."""

VIEWS_README = """
- Views: every moment is seen by {views} cameras, one row each, consecutive and in random order;
  the rows of one moment share its `episode` and `frame` and the recorded action. An error of the
  moment is in all its rows, an error of one image (glitch, swap, snap) in one row
  only.{per_view}"""

PER_VIEW_README = """ Here
  the errors fall on single views: the misleading shares count rows, and a moment can have
  several wrong views."""

ERROR_DESCRIPTIONS = {
    "glitch": "single captures record another behaviour's pose (>= {min_distance} rad away)",
    "wrong-behaviour": "runs of consecutive frames record another behaviour's pose",
    "mirror": "runs of frames record the mirror image of the pose (the arms exchanged)",
    "lag": "runs of frames record the action of a frame {lag} frames later",
    "careless": "whole episodes by a careless operator ({careless} rad error per angle)",
    "offset": "whole episodes of a demonstrator {offset} rad off on {joints} joints",
    "swap": "single captures whose keypoints have left and right exchanged",
    "snap": "single captures with an elbow or wrist keypoint on the other arm's",
}


def write_benchmark(
    bench: NaoBenchmark, out_dir: str | Path, staging: Staging | None = None
) -> list[Path]:
    """Write the benchmark's CSV files, ``benchmark.json`` and ``README.md`` into ``out_dir``,
    all of them or none, and return their paths; through ``staging`` when given, so that they
    land together with the caller's other outputs."""
    if staging is None:
        with all_or_nothing() as own:
            return write_benchmark(bench, out_dir, own)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise DemoscrubError(f"{out_dir}: exists and is not a folder")
    written = []

    def target(name: str) -> Path:
        written.append(out_dir / name)
        return staging.file(out_dir / name)

    write_demoset(bench.clean, target("train_clean.csv"))
    for share, demos in bench.corrupted.items():
        write_demoset(demos, target(f"train_{share_tag(share)}.csv"))
        bench.labels[share].to_csv(target(f"labels_{share_tag(share)}.csv"), index=False)
    write_demoset(bench.reference, target("reference.csv"))
    write_demoset(bench.test, target("test.csv"))
    target("benchmark.json").write_text(json.dumps(benchmark_metadata(bench), indent=2) + "\n")
    settings = {"min_distance": MIN_MISLEADING_DISTANCE, "lag": "{}-{}".format(*LAG_FRAMES),
                "careless": CARELESS_ERROR_STD, "offset": OFFSET_RAD,
                "joints": "{}-{}".format(*OFFSET_JOINTS)}
    errors = "\n".join(f"- `{kind}`: {ERROR_DESCRIPTIONS[kind].format(**settings)}."
                       for kind in bench.errors)
    target("README.md").write_text(README.format(
        regime=bench.regime, seed=bench.seed, train=len(bench.clean),
        reference=len(bench.reference), test=len(bench.test), errors=errors,
        performer=("" if bench.regime == "iid" else ", `performer`") + (
            ",\n  `frame` (the motion-capture frame of the capture in the behaviour's clip)"
            if bench.regime == "mocap" else
            ",\n  `frame` (the moment's position in its episode)" if bench.views > 1 else ""),
        motion=MOCAP_README if bench.regime == "mocap" else "",
        views="" if bench.views == 1 else VIEWS_README.format(
            views=bench.views, per_view=PER_VIEW_README if bench.per_view else ""),
    ))
    return [*written, out_dir / "benchmark.json", out_dir / "README.md"]
