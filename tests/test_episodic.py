"""Layout detection, dispatch to the readers, and episode-level results."""

import json
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from demoscrub.data.episodic import (
    detect_format,
    episode_table,
    plot_episode_influence,
    read_episodic,
)
from demoscrub.data.steps import assemble, is_image, split_keys, step_matrix
from demoscrub.errors import DemoscrubError


def robomimic_file(path: Path) -> Path:
    with h5py.File(path, "w") as f:
        for k in range(3):
            f[f"data/demo_{k}/obs/joint_pos"] = np.full((2, 2), k, dtype=np.float64)
            f[f"data/demo_{k}/actions"] = np.full((2, 1), -k, dtype=np.float64)
        f["mask/train"] = np.array(["demo_0", "demo_2"], dtype="S")
    return path


def minari_folder(root: Path) -> Path:
    file = root / "data" / "main_data.hdf5"
    file.parent.mkdir(parents=True)
    with h5py.File(file, "w") as f:
        for k in range(2):
            f[f"episode_{k}/observations"] = np.full((3, 2), k, dtype=np.float64)
            f[f"episode_{k}/actions"] = np.full((2, 1), -k, dtype=np.float64)
    return root


def lerobot_folder(root: Path) -> Path:
    (root / "meta").mkdir(parents=True)
    features = {
        "observation.state": {"dtype": "float32", "shape": [2], "names": None},
        "action": {"dtype": "float32", "shape": [1], "names": None},
    }
    info = {
        "codebase_version": "v2.1",
        "chunks_size": 1000,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "features": features,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))
    lines = [json.dumps({"episode_index": e, "tasks": [], "length": 2}) for e in range(2)]
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines))
    (root / "data" / "chunk-000").mkdir(parents=True)
    for e in range(2):
        table = pa.table(
            {
                "observation.state": [[float(e), float(e)]] * 2,
                "action": [[-float(e)]] * 2,
                "episode_index": [e, e],
                "index": [2 * e, 2 * e + 1],
            }
        )
        pq.write_table(table, root / "data" / "chunk-000" / f"episode_{e:06d}.parquet")
    return root


def test_detects_each_layout(tmp_path):
    assert detect_format(robomimic_file(tmp_path / "a.hdf5")) == "robomimic"
    assert detect_format(minari_folder(tmp_path / "m")) == "minari"
    assert detect_format(tmp_path / "m" / "data" / "main_data.hdf5") == "minari"
    assert detect_format(lerobot_folder(tmp_path / "l")) == "lerobot"
    pd.DataFrame({"state.x": [1.0, 2.0], "action.y": [0.0, 1.0]}).to_csv(tmp_path / "t.csv")
    assert detect_format(tmp_path / "t.csv") == "table"


def test_unknown_layouts_are_refused_with_what_was_found(tmp_path):
    with pytest.raises(DemoscrubError, match="no such file"):
        detect_format(tmp_path / "missing.hdf5")
    with pytest.raises(DemoscrubError, match="neither a LeRobot"):
        detect_format(tmp_path)
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["weights"] = np.zeros(2)
    with pytest.raises(DemoscrubError, match=r"top-level keys are \['weights'\]"):
        detect_format(tmp_path / "other.h5")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(DemoscrubError, match="unknown format '.txt'"):
        detect_format(tmp_path / "notes.txt")


def test_dispatches_to_the_readers(tmp_path):
    train = read_episodic(robomimic_file(tmp_path / "a.hdf5"), obs_keys="joint_pos", mask="train")
    assert sorted(set(train.episodes)) == ["demo_0", "demo_2"]
    assert train.states[-1].tolist() == [2.0, 2.0]
    minari = read_episodic(minari_folder(tmp_path / "m"), episodes=[1])
    assert minari.states.tolist() == [[1.0, 1.0]] * 2
    lerobot = read_episodic(lerobot_folder(tmp_path / "l"), episodes=[1])
    assert lerobot.actions.tolist() == [[-1.0]] * 2
    with pytest.raises(DemoscrubError, match="only in robomimic"):
        read_episodic(tmp_path / "m", mask="train")


def test_table_episodes_are_selected_by_the_episode_column(tmp_path):
    frame = pd.DataFrame(
        {"episode": [0, 0, 1, 2], "state.x": [1.0, 2, 3, 4], "action.y": [0.0] * 4}
    )
    frame.to_csv(tmp_path / "t.csv", index=False)
    assert read_episodic(tmp_path / "t.csv", episodes=[0, 2]).states[:, 0].tolist() == [1, 2, 4]
    with pytest.raises(DemoscrubError, match="no episode 5"):
        read_episodic(tmp_path / "t.csv", episodes=[5])


def test_step_matrix_names_and_image_rule():
    matrix, names = step_matrix(np.arange(12).reshape(3, 2, 2), "state.rot", "rot")
    assert matrix.shape == (3, 4) and names == [
        "state.rot[0,0]",
        "state.rot[0,1]",
        "state.rot[1,0]",
        "state.rot[1,1]",
    ]
    assert step_matrix(np.arange(3), "state.z", "z")[1] == ["state.z"]
    assert is_image((84, 84, 3), np.float32) and is_image((84, 84), np.uint8)
    assert not is_image((3, 3), np.float64) and not is_image((7,), np.uint8)
    assert split_keys(" a, b ,,c") == ["a", "b", "c"] and split_keys(None) == []


def test_assemble_labels_steps_by_episode():
    ds = assemble(
        [(4, np.zeros((2, 1)), np.zeros((2, 1))), (7, np.ones((1, 1)), np.ones((1, 1)))],
        ["s"],
        ["a"],
        "mem",
    )
    assert ds.episodes.tolist() == [4, 4, 7] and ds.ids.tolist() == ["4:0", "4:1", "7:0"]
    with pytest.raises(DemoscrubError, match="no episodes selected"):
        assemble([], ["s"], ["a"], "mem")


def test_episode_table_sums_ranks_and_removal():
    episodes = np.array(["b", "b", "a", "c", "c", "c"])
    influence = np.array([-1.0, -2.0, 0.5, 1.0, -0.5, 2.0])
    removed = np.array([True, True, False, True, False, False])
    table = episode_table(episodes, influence, removed)
    assert table["episode"].tolist() == ["b", "a", "c"]  # order of first appearance
    assert table["n_steps"].tolist() == [2, 1, 3]
    np.testing.assert_allclose(table["score"], [-3.0, 0.5, 2.5])
    np.testing.assert_allclose(table["mean_score"], [-1.5, 0.5, 2.5 / 3])
    assert table["n_removed"].tolist() == [2, 0, 1]
    assert table["removed"].tolist() == [True, False, False]  # removed only when all steps are
    assert table["rank"].tolist() == [1, 2, 3]
    with pytest.raises(DemoscrubError, match="one per step"):
        episode_table(episodes, influence[:3], removed)


def test_episode_influence_figure_is_written(tmp_path):
    table = episode_table(np.array([0, 1, 2]), np.array([-1.0, 0.2, 0.4]), np.array([1, 0, 0]))
    plot_episode_influence(table, tmp_path / "episodes.png")
    assert (tmp_path / "episodes.png").read_bytes()[:4] == b"\x89PNG"
    assert [p.name for p in tmp_path.iterdir()] == ["episodes.png"]
