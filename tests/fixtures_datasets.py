"""Small data sets in every layout demoscrub reads, under the names the documentation uses.

One generated task (``demoscrub.experiments.synthetic``: 4 states, 3 actions, 10 % misleading)
fills the tables and the LeRobot and Minari folders, so a reference table fits every training
layout. The robomimic file is the one ``test_cli_datasets`` builds, with robomimic's own key names
(``robot0_eef_pos``, ``mask/better``, ``mask/worse_okay``).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from test_cli_datasets import robomimic_with_bad_operator

from demoscrub.data.demoset import DemoSet
from demoscrub.data.io import write_demoset
from demoscrub.experiments.synthetic import synthetic_sets
from demoscrub.nao.limits import JOINT_NAMES

OPENPOSE_FRAMES = Path(__file__).parent / "data" / "openpose" / "body25"

#: Taught arm angles for the three OpenPose frames, inside the Nao's hardware limits.
TAUGHT_ANGLES = np.array(
    [
        [1.40, 0.15, -1.20, -0.40, 1.40, -0.15, 1.20, 0.40],
        [1.35, 0.20, -1.10, -0.50, 1.35, -0.20, 1.10, 0.50],
        [1.30, 0.25, -1.00, -0.60, 1.30, -0.25, 1.00, 0.60],
    ]
)


def task_sets(
    n_train: int = 120, n_ref: int = 48, bad_frac: float = 0.1, steps: int = 5, seed: int = 2
):
    """(train, reference, test, misleading rows) of one task; train has episodes of ``steps``."""
    train, held_out, bad = synthetic_sets(
        n_train=n_train, n_ref=2 * n_ref, bad_frac=bad_frac, seed=seed
    )
    train = DemoSet(train.states, train.actions, ids=train.ids,
                    episodes=np.arange(n_train) // steps, source=train.source)
    reference = held_out.subset(np.arange(n_ref))
    test = held_out.subset(np.arange(n_ref, 2 * n_ref))
    return train, reference, test, bad


def with_misleading_episodes(data: DemoSet, episodes) -> DemoSet:
    """``data`` with every action of ``episodes`` turned the wrong way (a careless operator)."""
    rows = np.isin(data.episodes, list(episodes))
    actions = data.actions.copy()
    actions[rows] = 0.5 - actions[rows]
    return DemoSet(data.states, actions, data.state_names, data.action_names, data.ids,
                   data.episodes, source=data.source)


def episodes_of(data: DemoSet) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(episode, states, actions) per episode, in order of first appearance."""
    labels = np.asarray(data.episodes)
    _, first = np.unique(labels, return_index=True)
    return [
        (int(labels[i]), data.states[labels == labels[i]], data.actions[labels == labels[i]])
        for i in sorted(first)
    ]


def write_lerobot_v30(root: Path, data: DemoSet) -> Path:
    """A LeRobot v3.0 folder holding ``data``'s episodes (renumbered 0..E-1) in one data file."""
    episodes = episodes_of(data)
    lengths = [len(s) for _, s, _ in episodes]
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int)
    state_dim, action_dim = data.state_dim, data.action_dim
    frames = pa.table(
        {
            "observation.state": pa.array(
                data.states.tolist(), type=pa.list_(pa.float32(), state_dim)
            ),
            "action": pa.array(data.actions.tolist(), type=pa.list_(pa.float32(), action_dim)),
            "timestamp": pa.array(np.concatenate([np.arange(n) / 10 for n in lengths]),
                                  type=pa.float32()),
            "frame_index": np.concatenate([np.arange(n) for n in lengths]),
            "episode_index": np.repeat(np.arange(len(lengths)), lengths),
            "index": np.arange(sum(lengths)),
            "task_index": np.zeros(sum(lengths), dtype=np.int64),
        }
    )
    (root / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(frames, root / "data" / "chunk-000" / "file-000.parquet")
    meta = root / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(
        pa.Table.from_pylist(
            [
                {
                    "episode_index": e,
                    "tasks": ["reach"],
                    "length": n,
                    "data/chunk_index": 0,
                    "data/file_index": 0,
                    "dataset_from_index": int(start),
                    "dataset_to_index": int(start + n),
                    "meta/episodes/chunk_index": 0,
                    "meta/episodes/file_index": 0,
                }
                for e, (n, start) in enumerate(zip(lengths, starts, strict=True))
            ]
        ),
        meta / "episodes" / "chunk-000" / "file-000.parquet",
    )
    pq.write_table(pa.table({"task_index": [0], "task": ["reach"]}), meta / "tasks.parquet")

    def feature(dtype: str, shape: int) -> dict:
        return {"dtype": dtype, "shape": [shape], "names": None}

    info = {
        "codebase_version": "v3.0",
        "robot_type": "test",
        "total_episodes": len(lengths),
        "total_frames": sum(lengths),
        "total_tasks": 1,
        "chunks_size": 1000,
        "fps": 10,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "features": {
            "observation.state": feature("float32", state_dim),
            "action": feature("float32", action_dim),
            "timestamp": feature("float32", 1),
            "frame_index": feature("int64", 1),
            "episode_index": feature("int64", 1),
            "index": feature("int64", 1),
            "task_index": feature("int64", 1),
        },
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    return root


def write_minari(root: Path, data: DemoSet, seed: int = 0) -> Path:
    """A Minari data set folder holding ``data``'s episodes as ``episode_<episode>`` groups; each
    gets the final observation Minari records after the last action."""
    rng = np.random.default_rng(seed)
    file = root / "data" / "main_data.hdf5"
    file.parent.mkdir(parents=True)
    episodes = episodes_of(data)
    with h5py.File(file, "w") as f:
        f.attrs["total_episodes"] = len(episodes)
        for episode, states, actions in episodes:
            group = f.create_group(f"episode_{episode}")
            group.attrs["id"] = episode
            group.attrs["total_steps"] = len(actions)
            final = rng.normal(size=(1, states.shape[1]))
            group["observations"] = np.vstack([states, final])
            group["actions"] = actions
            group["rewards"] = np.zeros(len(actions))
            group["terminations"] = np.zeros(len(actions), bool)
            group["truncations"] = np.zeros(len(actions), bool)
    (root / "data" / "metadata.json").write_text(json.dumps({"dataset_id": root.name}))
    return root


def write_robomimic(path: Path) -> Path:
    """A robomimic low-dim file: 24 demos, mask/better (6) and mask/worse_okay (18, one bad)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return robomimic_with_bad_operator(path, steps=10)


def write_openpose_frames(folder: Path) -> Path:
    """Three BODY_25 OpenPose frames: complete, left wrist missing, nobody."""
    shutil.copytree(OPENPOSE_FRAMES, folder)
    return folder


def write_angles(path: Path, frames: Path) -> Path:
    """Angles a human taught for each OpenPose frame in ``frames`` (a ``frame`` column + joints)."""
    labels = sorted(p.name.removesuffix("_keypoints.json") for p in frames.glob("*.json"))
    table = pd.DataFrame(TAUGHT_ANGLES[: len(labels)], columns=list(JOINT_NAMES))
    table.insert(0, "frame", labels)
    table.to_csv(path, index=False)
    return path


def write_photo(path: Path) -> Path:
    """scikit-image's astronaut photo (a performer whose left wrist is hidden)."""
    import cv2
    from skimage import data

    if not cv2.imwrite(str(path), cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: could not be written")
    return path


def write_tables(folder: Path) -> tuple[DemoSet, DemoSet, DemoSet]:
    """train.csv, ref.csv and test.csv of the generated task; returns the sets."""
    train, reference, test, _ = task_sets()
    write_demoset(train, folder / "train.csv")
    write_demoset(reference, folder / "ref.csv")
    write_demoset(test, folder / "test.csv")
    return train, reference, test
