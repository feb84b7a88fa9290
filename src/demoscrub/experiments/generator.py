"""The Nao behaviour-imitation benchmark: training, reference and test sets like the paper's.

A demonstration pairs the detected 2D keypoints of a performer (the state) with the 8 Nao arm
angles a human set by moving the robot's arms to copy the performer (kinesthetic teaching: the
true angles plus the demonstrator's error). Training demonstrations come from ordinary humans of
varied skill, the reference and test sets from a skilled teacher. Misleading demonstrations (the
paper's Fig. 2 d-f) record another behaviour's pose, at least :data:`MIN_MISLEADING_DISTANCE` from
the true angles.

Two recording regimes:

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

Misleading demonstrations replace the actions of single captures: the rows to corrupt are taken
round-robin over the episodes in random order, so each episode holds at most one misleading
capture until the share exceeds one per episode (above 1/8 with 8 frames an episode) and then
they spread evenly. The sets are nested: the misleading rows of a smaller share are misleading,
with the same actions, in every larger share.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from demoscrub.atomic import atomic_path, write_text
from demoscrub.data.demoset import DemoSet
from demoscrub.data.io import write_demoset
from demoscrub.errors import DemoscrubError
from demoscrub.experiments.behaviours import (
    BEHAVIOUR_NAMES,
    behaviour_motions,
    behaviour_spreads,
    sample_behaviours,
    sample_poses,
)
from demoscrub.experiments.performer import (
    STATE_NAMES,
    observe,
    sample_bodies,
    sample_cameras,
)
from demoscrub.nao.limits import HARDWARE_LIMITS, JOINT_NAMES, clip_to

ACTION_NAMES: tuple[str, ...] = tuple(f"action.{name}" for name in JOINT_NAMES)
REGIMES: tuple[str, ...] = ("iid", "sessions")
MISLEADING_SHARES: tuple[float, ...] = (0.02, 0.04, 0.08, 0.16, 0.32)
#: Least Euclidean distance (rad, over the 8 angles) of a misleading action from the true pose.
MIN_MISLEADING_DISTANCE = 1.0
#: Rounds of redrawing misleading candidates before a minimum distance counts as unreachable.
MISLEADING_DRAWS = 100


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


@dataclass(frozen=True)
class Demonstrator:
    """Who moves the robot in kinesthetic teaching: the range (rad) of their per-joint error
    standard deviation; each session (``sessions``) or demonstration (``iid``) draws one value."""

    name: str
    joint_error: tuple[float, float]


ORDINARY_HUMAN = Demonstrator("ordinary human", (0.04, 0.12))
TEACHER = Demonstrator("teacher", (0.02, 0.04))


@dataclass
class Recording:
    """What was shown and seen, before the demonstrator records actions: one row per capture."""

    true_angles: np.ndarray
    behaviour: np.ndarray
    episode: np.ndarray
    states: np.ndarray
    error_std: np.ndarray
    performer: np.ndarray | None = None


@dataclass
class NaoBenchmark:
    """The generated sets: clean and corrupted training sets, labels, reference and test sets.

    ``labels[share]`` has one row per training demonstration of ``corrupted[share]``: ``id``,
    ``misleading`` (0/1) and ``angle_error`` (Euclidean distance, rad, between the recorded and
    the true angles). ``truth`` holds the true angles of the training demonstrations.
    """

    clean: DemoSet
    corrupted: dict[float, DemoSet]
    labels: dict[float, pd.DataFrame]
    reference: DemoSet
    test: DemoSet
    regime: str
    seed: int
    truth: np.ndarray = field(repr=False)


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
) -> np.ndarray:
    """Recorded angles ``[n, 8]`` of another behaviour's pose for each row, each at least
    ``min_distance`` (Euclidean, rad) from its true angles after the demonstrator's error.

    Candidates are drawn with the behaviours' frequencies and redrawn until they qualify.
    """
    recorded = np.empty_like(true_angles)
    todo = np.arange(len(true_angles))
    for _ in range(MISLEADING_DRAWS):
        other = sample_behaviours(len(todo), rng)
        candidate = kinesthetic_actions(
            sample_poses(other, rng), error_std[todo], np.arange(len(todo)), rng
        )
        distance = np.linalg.norm(candidate - true_angles[todo], axis=1)
        far = (other != behaviour[todo]) & (distance >= min_distance)
        recorded[todo[far]] = candidate[far]
        todo = todo[~far]
        if not len(todo):
            return recorded
    raise DemoscrubError(
        f"no pose of another behaviour lies {min_distance} rad from the pose of row {todo[0]} "
        f"in {MISLEADING_DRAWS} draws; use a smaller minimum distance"
    )


def record_iid(n: int, demonstrator: Demonstrator, rng: np.random.Generator) -> Recording:
    """``n`` independent captures: behaviour, pose, body, camera and skill drawn for each."""
    behaviour = sample_behaviours(n, rng)
    angles = sample_poses(behaviour, rng)
    states = observe(angles, sample_bodies(n, rng), sample_cameras(n, rng), rng)
    error_std = rng.uniform(*demonstrator.joint_error, size=n)
    return Recording(angles, behaviour, np.arange(n), states, error_std)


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

    body = sample_bodies(performers, rng).take(performer)
    cameras = sample_cameras(performers * CAMERAS_PER_SESSION, rng)
    view = rng.integers(CAMERAS_PER_SESSION, size=n)
    states = observe(angles, body, cameras.take(performer * CAMERAS_PER_SESSION + view), rng)
    error_std = rng.uniform(*demonstrator.joint_error, size=performers)[performer]
    return Recording(angles, episode_behaviour[episode], episode, states, error_std, performer)


def _demoset(prefix: str, recording: Recording, actions: np.ndarray, regime: str) -> DemoSet:
    n = len(actions)
    extra = {"behaviour": np.asarray(BEHAVIOUR_NAMES)[recording.behaviour]}
    if recording.performer is not None:
        extra["performer"] = np.char.add(f"{prefix}-p", recording.performer.astype(str))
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


def generate_benchmark(regime: str = "iid", small: bool = False, seed: int = 0) -> NaoBenchmark:
    """Generate the clean and corrupted training sets, the reference and the test set.

    Parameters
    ----------
    regime
        ``"iid"`` or ``"sessions"`` (see the module docstring).
    small
        Sizes of :data:`SMALL_SIZES` instead of the paper's :data:`PAPER_SIZES`.
    seed
        Seed of every random choice; the same seed gives the same benchmark.
    """
    if regime not in REGIMES:
        raise DemoscrubError(f"unknown regime {regime!r}; expected one of {', '.join(REGIMES)}")
    sizes = SMALL_SIZES if small else PAPER_SIZES
    train_rng, reference_rng, test_rng, misleading_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4)
    )
    if regime == "iid":
        train = record_iid(sizes.train, ORDINARY_HUMAN, train_rng)
        reference = record_iid(sizes.reference, TEACHER, reference_rng)
        test = record_iid(sizes.test, TEACHER, test_rng)
    else:
        train = record_sessions(sizes.train, sizes.train_performers, ORDINARY_HUMAN, train_rng)
        reference = record_sessions(
            sizes.reference, sizes.reference_performers, TEACHER, reference_rng
        )
        test = record_sessions(sizes.test, sizes.test_performers, TEACHER, test_rng)

    clean_actions = kinesthetic_actions(
        train.true_angles, train.error_std, train.episode, train_rng
    )
    clean = _demoset("train", train, clean_actions, regime)
    order = misleading_order(train.episode, misleading_rng)
    most = order[: round(max(MISLEADING_SHARES) * sizes.train)]
    wrong = misleading_actions(
        train.true_angles[most], train.behaviour[most], train.error_std[most], misleading_rng
    )
    corrupted, labels = {}, {}
    for share in MISLEADING_SHARES:
        count = round(share * sizes.train)
        actions = clean_actions.copy()
        actions[most[:count]] = wrong[:count]
        misleading = np.zeros(sizes.train, dtype=int)
        misleading[most[:count]] = 1
        corrupted[share] = _demoset("train", train, actions, regime)
        labels[share] = pd.DataFrame({
            "id": corrupted[share].ids,
            "misleading": misleading,
            "angle_error": np.linalg.norm(actions - train.true_angles, axis=1),
        })
    return NaoBenchmark(
        clean=clean,
        corrupted=corrupted,
        labels=labels,
        reference=_demoset(
            "ref", reference,
            kinesthetic_actions(reference.true_angles, reference.error_std, reference.episode,
                                reference_rng),
            regime,
        ),
        test=_demoset(
            "test", test,
            kinesthetic_actions(test.true_angles, test.error_std, test.episode, test_rng),
            regime,
        ),
        regime=regime,
        seed=seed,
        truth=train.true_angles,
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
        "min_misleading_distance_rad": MIN_MISLEADING_DISTANCE,
        "state_columns": list(STATE_NAMES),
        "action_columns": list(ACTION_NAMES),
        "state_units": "pixels of a 640x480 image, x right, y down",
        "action_units": "radians, Nao joint angles inside the hardware limits",
        "demonstrators": {d.name: {"joint_error_std_rad": list(d.joint_error)}
                          for d in (ORDINARY_HUMAN, TEACHER)},
        "frames_per_episode": FRAMES_PER_EPISODE if bench.regime == "sessions" else 1,
        "behaviours": list(BEHAVIOUR_NAMES),
    }


README = """# Nao behaviour-imitation benchmark ({regime}, seed {seed})

Generated by `demoscrub benchmark nao-imitation`; see docs/benchmark.md for the model.

- `train_clean.csv`: {train} training demonstrations by ordinary humans (kinesthetic teaching).
- `train_XX.csv`: the same states with XX % of the actions replaced by misleading ones;
  `labels_XX.csv`: per demonstration `id`, `misleading` (0/1), `angle_error` (rad, Euclidean
  distance of the recorded from the true 8 angles; misleading ones are >= {min_distance}).
- `reference.csv` ({reference}) and `test.csv` ({test}): demonstrations by the teacher.
- Columns: `id`, `episode`, `state.*` (keypoint pixels), `action.*` (Nao angles, rad),
  `behaviour` (the behaviour the performer shows){performer}.
- `benchmark.json`: sizes, counts and generation settings.
"""


def write_benchmark(bench: NaoBenchmark, out_dir: str | Path) -> list[Path]:
    """Write the benchmark's CSV files, ``benchmark.json`` and ``README.md`` into ``out_dir``
    (each file atomically) and return their paths."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise DemoscrubError(f"{out_dir}: exists and is not a folder")
    written = []

    def demoset(name: str, demos: DemoSet) -> None:
        write_demoset(demos, out_dir / name)
        written.append(out_dir / name)

    demoset("train_clean.csv", bench.clean)
    for share, demos in bench.corrupted.items():
        demoset(f"train_{share_tag(share)}.csv", demos)
        path = out_dir / f"labels_{share_tag(share)}.csv"
        with atomic_path(path) as tmp:
            bench.labels[share].to_csv(tmp, index=False)
        written.append(path)
    demoset("reference.csv", bench.reference)
    demoset("test.csv", bench.test)
    write_text(out_dir / "benchmark.json", json.dumps(benchmark_metadata(bench), indent=2) + "\n")
    write_text(out_dir / "README.md", README.format(
        regime=bench.regime, seed=bench.seed, train=len(bench.clean),
        reference=len(bench.reference), test=len(bench.test),
        min_distance=MIN_MISLEADING_DISTANCE,
        performer=", `performer`" if bench.regime == "sessions" else "",
    ))
    return [*written, out_dir / "benchmark.json", out_dir / "README.md"]
