"""LeRobot v2.1 and v3.0 folders: reading, the removal config, a new folder without episodes."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from demoscrub.data.lerobot import (
    column_matrix,
    column_stats,
    list_episodes,
    load_layout,
    pool_stats,
    read_lerobot,
    remap_splits,
    renumber,
    write_lerobot_removal,
    write_lerobot_without,
)
from demoscrub.errors import DemoscrubError

LENGTHS = [3, 4, 2, 5]
OFFSETS = np.concatenate([[0], np.cumsum(LENGTHS)[:-1]])


def states(e: int) -> np.ndarray:
    return 100 * e + 10 * np.arange(LENGTHS[e])[:, None] + np.arange(2, dtype=np.float64)


def actions(e: int) -> np.ndarray:
    return -(100 * e + 10 * np.arange(LENGTHS[e])[:, None] + np.arange(3, dtype=np.float64))


def episode_table(e: int) -> pa.Table:
    """An episode's frames as LeRobot stores them (fixed-size and variable list columns)."""
    n = LENGTHS[e]
    return pa.table(
        {
            "observation.state": pa.array(states(e).tolist(), type=pa.list_(pa.float32(), 2)),
            "action": pa.array(actions(e).tolist(), type=pa.list_(pa.float32())),
            "timestamp": pa.array(np.arange(n) / 10, type=pa.float32()),
            "frame_index": pa.array(np.arange(n), type=pa.int64()),
            "episode_index": pa.array(np.full(n, e), type=pa.int64()),
            "index": pa.array(OFFSETS[e] + np.arange(n), type=pa.int64()),
            "task_index": pa.array(np.zeros(n, dtype=np.int64)),
        }
    )


def stats(values: np.ndarray) -> dict:
    values = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    return {
        "min": values.min(0).tolist(),
        "max": values.max(0).tolist(),
        "mean": values.mean(0).tolist(),
        "std": values.std(0).tolist(),
        "count": [len(values)],
    }


def episode_stats(e: int) -> dict:
    table = episode_table(e)
    return {
        "observation.state": stats(states(e)),
        "action": stats(actions(e)),
        "episode_index": stats(table.column("episode_index").to_numpy()),
        "index": stats(table.column("index").to_numpy()),
    }


def info(version: str, data_path: str, video: bool = False) -> dict:
    features = {
        "observation.state": {"dtype": "float32", "shape": [2], "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": [3], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    if video:
        features["observation.images.top"] = {"dtype": "video", "shape": [8, 8, 3], "names": None}
    return {
        "codebase_version": version,
        "robot_type": "test",
        "total_episodes": len(LENGTHS),
        "total_frames": sum(LENGTHS),
        "total_tasks": 1,
        "chunks_size": 1000,
        "fps": 10,
        "splits": {"train": "0:3", "val": "3:4"},
        "data_path": data_path,
        "video_path": (
            "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        ),
        "features": features,
    }


def write_v21(root: Path, video: bool = False) -> Path:
    """A LeRobot v2.1 folder: one parquet per episode, episodes.jsonl, episodes_stats.jsonl."""
    meta = root / "meta"
    meta.mkdir(parents=True)
    layout = info(
        "v2.1", "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet", video
    )
    layout.update(total_chunks=1, total_videos=len(LENGTHS) if video else 0)
    (meta / "info.json").write_text(json.dumps(layout, indent=4))
    (meta / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "push"}) + "\n")
    (meta / "episodes.jsonl").write_text(
        "".join(
            json.dumps({"episode_index": e, "tasks": ["push"], "length": n}) + "\n"
            for e, n in enumerate(LENGTHS)
        )
    )
    (meta / "episodes_stats.jsonl").write_text(
        "".join(
            json.dumps({"episode_index": e, "stats": episode_stats(e)}) + "\n"
            for e in range(len(LENGTHS))
        )
    )
    (meta / "stats.json").write_text(
        json.dumps(
            {"observation.state": stats(np.vstack([states(e) for e in range(len(LENGTHS))]))}
        )
    )
    for e in range(len(LENGTHS)):
        path = root / "data" / "chunk-000" / f"episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(episode_table(e), path)
        if video:
            clip = root / "videos" / "chunk-000" / "observation.images.top" / f"episode_{e:06d}.mp4"
            clip.parent.mkdir(parents=True, exist_ok=True)
            clip.write_bytes(f"clip of episode {e}".encode())
    return root


def write_v30(root: Path, video: bool = False) -> Path:
    """A LeRobot v3.0 folder: episodes 0-1 in data file-000, 2-3 in file-001; two meta files."""
    meta = root / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True)
    layout = info("v3.0", "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", video)
    (meta / "info.json").write_text(json.dumps(layout, indent=4))
    pq.write_table(pa.table({"task_index": [0], "task": ["push"]}), meta / "tasks.parquet")
    (root / "data" / "chunk-000").mkdir(parents=True)
    files = {0: [0, 1], 1: [2, 3]}
    for file, episodes in files.items():
        data = pa.concat_tables([episode_table(e) for e in episodes])
        pq.write_table(data, root / "data" / "chunk-000" / f"file-{file:03d}.parquet")
        rows = []
        for e in episodes:
            row = {
                "episode_index": e,
                "tasks": ["push"],
                "length": LENGTHS[e],
                "data/chunk_index": 0,
                "data/file_index": file,
                "dataset_from_index": int(OFFSETS[e]),
                "dataset_to_index": int(OFFSETS[e] + LENGTHS[e]),
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": file,
            }
            for feature, values in episode_stats(e).items():
                for stat, value in values.items():
                    row[f"stats/{feature}/{stat}"] = value
            row["stats/index/q50"] = [float(np.quantile(OFFSETS[e] + np.arange(LENGTHS[e]), 0.5))]
            rows.append(row)
        pq.write_table(
            pa.Table.from_pylist(rows), meta / "episodes" / "chunk-000" / f"file-{file:03d}.parquet"
        )
    all_states = np.vstack([states(e) for e in range(len(LENGTHS))])
    (meta / "stats.json").write_text(json.dumps({"observation.state": stats(all_states)}))
    return root


def folder_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


WRITERS = {"v2.1": write_v21, "v3.0": write_v30}


@pytest.mark.parametrize("version", WRITERS)
def test_reads_every_frame_with_feature_names(tmp_path, version):
    root = WRITERS[version](tmp_path / "ds")
    ds = read_lerobot(root)
    np.testing.assert_array_equal(ds.states, np.vstack([states(e) for e in range(4)]))
    np.testing.assert_array_equal(ds.actions, np.vstack([actions(e) for e in range(4)]))
    assert list(ds.episodes) == [e for e in range(4) for _ in range(LENGTHS[e])]
    assert ds.ids[3] == "1:0"
    assert ds.state_names == ["observation.state.x", "observation.state.y"]
    assert ds.action_names == ["action[0]", "action[1]", "action[2]"]
    assert list_episodes(root) == [0, 1, 2, 3]


@pytest.mark.parametrize("version", WRITERS)
def test_episode_subset_and_chosen_keys(tmp_path, version):
    root = WRITERS[version](tmp_path / "ds")
    ds = read_lerobot(root, obs_keys="observation.state,timestamp", episodes=[3, 1])
    assert sorted(set(ds.episodes)) == [1, 3]
    np.testing.assert_array_equal(ds.states[:, :2], np.vstack([states(1), states(3)]))
    np.testing.assert_allclose(ds.states[:4, 2], np.arange(4) / 10, rtol=1e-6)
    assert ds.state_names[2] == "timestamp[0]"
    with pytest.raises(DemoscrubError, match=r"no episode\(s\) \[9\]"):
        read_lerobot(root, episodes=[9])


def test_missing_feature_unsupported_version_and_video_are_refused(tmp_path):
    root = write_v21(tmp_path / "ds", video=True)
    with pytest.raises(DemoscrubError, match="no feature 'observation.joints'; features are"):
        read_lerobot(root, obs_keys="observation.joints")
    with pytest.raises(DemoscrubError, match="holds videos; demoscrub needs numeric features"):
        read_lerobot(root, obs_keys="observation.images.top")
    layout = json.loads((root / "meta" / "info.json").read_text())
    (root / "meta" / "info.json").write_text(json.dumps(dict(layout, codebase_version="v1.6")))
    with pytest.raises(DemoscrubError, match="'v1.6' is not supported"):
        read_lerobot(root)
    with pytest.raises(DemoscrubError, match="not a LeRobot data set"):
        read_lerobot(tmp_path)


def test_ragged_list_column_is_refused():
    with pytest.raises(DemoscrubError, match="row 1 has 1 entries, not 2"):
        column_matrix(pa.array([[1.0, 2.0], [3.0]]), "f")


def test_removal_file_is_a_lerobot_edit_dataset_config(tmp_path):
    root = write_v30(tmp_path / "pusht")
    out = tmp_path / "removal.json"
    command = write_lerobot_removal(root, [3, 1], out, repo_id="me/pusht")
    assert json.loads(out.read_text()) == {
        "repo_id": "me/pusht",
        "root": str(root.resolve()),
        "new_repo_id": "me/pusht_demoscrub",
        "operation": {"type": "delete_episodes", "episode_indices": [1, 3]},
    }
    assert "--operation.type=delete_episodes --operation.episode_indices='[1, 3]'" in command
    with pytest.raises(DemoscrubError, match=r"no episode\(s\) \[7\]"):
        write_lerobot_removal(root, [7], tmp_path / "bad.json")
    with pytest.raises(DemoscrubError, match="removing all 4 episodes"):
        write_lerobot_removal(root, range(4), tmp_path / "bad.json")
    assert not (tmp_path / "bad.json").exists()


def test_nothing_to_delete_still_replaces_an_older_removal_file(tmp_path):
    # An older run's list must not survive to be run by mistake.
    root = write_v30(tmp_path / "pusht")
    out = tmp_path / "removal.json"
    write_lerobot_removal(root, [3, 1], out, repo_id="me/pusht")
    assert write_lerobot_removal(root, [], out, repo_id="me/pusht") is None
    assert json.loads(out.read_text())["operation"] == {
        "type": "delete_episodes", "episode_indices": []}


@pytest.mark.parametrize("version", WRITERS)
def test_folder_without_episodes_reads_back_reindexed(tmp_path, version):
    root = WRITERS[version](tmp_path / "ds")
    before = folder_digest(root)
    out = write_lerobot_without(root, [1, 3], tmp_path / "clean")
    assert folder_digest(root) == before
    ds = read_lerobot(out)
    assert list(ds.episodes) == [0] * 3 + [1] * 2
    np.testing.assert_array_equal(ds.states, np.vstack([states(0), states(2)]))
    np.testing.assert_array_equal(ds.actions, np.vstack([actions(0), actions(2)]))
    layout = load_layout(out)
    assert layout.episode_index == [0, 1] and layout.lengths == [3, 2]
    assert layout.info["total_episodes"] == 2 and layout.info["total_frames"] == 5
    assert layout.info["splits"] == {"train": "0:2", "val": "2:2"}
    data = pa.concat_tables(pq.read_table(p) for p in sorted((out / "data").rglob("*.parquet")))
    assert data.column("index").to_pylist() == list(range(5))
    assert data.column("frame_index").to_pylist() == [0, 1, 2, 0, 1]
    assert data.schema.field("observation.state").type == pa.list_(pa.float32(), 2)
    pooled = json.loads((out / "meta" / "stats.json").read_text())["observation.state"]
    kept = np.vstack([states(0), states(2)])
    np.testing.assert_allclose(pooled["mean"], kept.mean(0))
    np.testing.assert_allclose(pooled["std"], kept.std(0))
    assert pooled["count"] == [5]


def test_v21_episode_metadata_stats_and_videos_follow_the_episodes(tmp_path):
    root = write_v21(tmp_path / "ds", video=True)
    out = write_lerobot_without(root, [1], tmp_path / "clean")
    records = [
        json.loads(line) for line in (out / "meta" / "episodes.jsonl").read_text().splitlines()
    ]
    assert [(r["episode_index"], r["length"]) for r in records] == [(0, 3), (1, 2), (2, 5)]
    per_episode = [
        json.loads(x) for x in (out / "meta" / "episodes_stats.jsonl").read_text().splitlines()
    ]
    index_stats = per_episode[1]["stats"]["index"]  # old episode 2, now rows 3..4
    assert (
        index_stats["min"] == [3.0] and index_stats["max"] == [4.0] and index_stats["count"] == [2]
    )
    assert per_episode[2]["stats"]["episode_index"]["mean"] == [2.0]
    clip = out / "videos" / "chunk-000" / "observation.images.top" / "episode_000001.mp4"
    assert clip.read_bytes() == b"clip of episode 2"
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["total_videos"] == 3 and info["total_chunks"] == 1
    assert (out / "meta" / "tasks.jsonl").read_text() == (root / "meta" / "tasks.jsonl").read_text()


def test_v30_episode_metadata_points_at_the_new_rows(tmp_path):
    root = write_v30(tmp_path / "ds")
    out = write_lerobot_without(root, [0, 3], tmp_path / "clean")
    episodes = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    assert episodes.column("episode_index").to_pylist() == [0, 1]
    assert episodes.column("dataset_from_index").to_pylist() == [0, 4]
    assert episodes.column("dataset_to_index").to_pylist() == [4, 6]
    assert episodes.column("data/file_index").to_pylist() == [0, 1]
    assert episodes.column("stats/index/min").to_pylist() == [[0], [4]]
    assert episodes.column("stats/index/q50").to_pylist() == [[1.5], [4.5]]
    assert not (out / "data" / "chunk-000" / "file-002.parquet").exists()
    assert (out / "meta" / "tasks.parquet").read_bytes() == (
        root / "meta" / "tasks.parquet"
    ).read_bytes()


def test_v30_with_videos_is_refused_and_nothing_written(tmp_path):
    root = write_v30(tmp_path / "ds", video=True)
    with pytest.raises(DemoscrubError, match="re-encoding"):
        write_lerobot_without(root, [1], tmp_path / "clean")
    assert not (tmp_path / "clean").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]  # the staging folder is gone too


def test_output_folder_must_be_new_and_outside_the_input(tmp_path):
    root = write_v21(tmp_path / "ds")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("keep me")
    with pytest.raises(DemoscrubError, match="not an empty folder"):
        write_lerobot_without(root, [1], tmp_path / "full")
    with pytest.raises(DemoscrubError, match="outside the input"):
        write_lerobot_without(root, [1], root / "clean")
    assert (tmp_path / "full" / "x").read_text() == "keep me"
    (tmp_path / "empty").mkdir()
    assert load_layout(write_lerobot_without(root, [], tmp_path / "empty")).episode_index == [
        0,
        1,
        2,
        3,
    ]


def test_renumber_closed_form():
    plan = renumber([0, 1, 2, 3], [3, 4, 2, 5], [1])
    assert plan["old"].tolist() == [0, 2, 3]
    assert plan["new"].tolist() == [0, 1, 2]
    assert plan["start"].tolist() == [0, 3, 5]
    assert plan["stop"].tolist() == [3, 5, 10]


def test_remap_splits_counts_kept_episodes_before_each_bound():
    assert remap_splits({"train": "0:8", "test": "8:10"}, np.array([0, 2, 5, 8, 9])) == {
        "train": "0:3",
        "test": "3:5",
    }
    with pytest.raises(DemoscrubError, match="not a range"):
        remap_splits({"train": "all"}, np.array([0]))


def test_pooled_stats_equal_stats_of_the_concatenated_episodes():
    rng = np.random.default_rng(0)
    episodes = [rng.normal(i, 1 + i, size=(n, 3)) for i, n in enumerate([5, 9, 2])]
    pooled = pool_stats([stats(e) for e in episodes])
    direct = stats(np.vstack(episodes))
    for stat in ("min", "max", "mean", "std", "count"):
        np.testing.assert_allclose(pooled[stat], direct[stat])


def test_column_stats_keep_shape_and_compute_quantiles():
    out = column_stats(np.arange(10, 20), {"min": [0], "q10": [0.0], "count": [0]})
    assert out == {"min": [10.0], "q10": [pytest.approx(10.9)], "count": [10]}


def edit_json(path: Path, change) -> None:
    path.write_text(json.dumps(change(json.loads(path.read_text()))))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda i: [i], "info.json: holds a JSON list, expected an object"),
        (lambda i: dict(i, features=["action"]), "'features' must map each feature"),
        (lambda i: dict(i, features={"action": 3}), "'features' must map each feature"),
        (lambda i: dict(i, data_path=7), "'data_path' must be a path template"),
        (lambda i: dict(i, chunks_size=0), "'chunks_size' 0 is not a positive integer"),
        (lambda i: dict(i, data_path="data/{chunk}.parquet"), "does not fit the fields"),
        (lambda i: dict(i, data_path="data/{episode_index.x}"), "does not fit the fields"),
    ],
)
def test_odd_info_json_is_refused_naming_it(tmp_path, change, message):
    root = write_v21(tmp_path / "ds")
    edit_json(root / "meta" / "info.json", change)
    with pytest.raises(DemoscrubError, match=message) as info:
        read_lerobot(root)
    assert str(root) in str(info.value)


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("{not json", "episodes.jsonl: line 5: not JSON"),
        ("[1, 2]", "episodes.jsonl: line 5: expected a JSON object"),
        ('{"episode_index": 4}', "lacks a non-negative integer 'episode_index' and 'length'"),
        ('{"episode_index": "4", "length": 1}', "lacks a non-negative integer"),
        ('{"episode_index": 3, "length": 5}', "episode 3 is listed more than once"),
    ],
)
def test_odd_episode_records_are_refused_naming_the_line(tmp_path, line, message):
    root = write_v21(tmp_path / "ds")
    with open(root / "meta" / "episodes.jsonl", "a") as handle:
        handle.write(line + "\n")
    with pytest.raises(DemoscrubError, match=message):
        read_lerobot(root)


@pytest.mark.parametrize("version", WRITERS)
def test_a_damaged_parquet_file_is_refused_in_one_line_naming_it(tmp_path, version):
    root = WRITERS[version](tmp_path / "ds")
    damaged = sorted((root / "data").rglob("*.parquet"))[0]
    damaged.write_bytes(damaged.read_bytes()[:-20])
    with pytest.raises(DemoscrubError, match="cannot be read as parquet: ") as info:
        read_lerobot(root)
    assert str(damaged) in str(info.value) and "\n" not in str(info.value)


def test_damaged_or_odd_v30_episode_metadata_is_refused(tmp_path):
    root = write_v30(tmp_path / "ds")
    meta = root / "meta" / "episodes" / "chunk-000" / "file-001.parquet"
    table = pq.read_table(meta)
    position = table.schema.get_field_index("dataset_to_index")
    pq.write_table(table.set_column(position, "dataset_to_index", pa.array([1.5, 2.5])), meta)
    with pytest.raises(DemoscrubError, match="'dataset_to_index' must hold integers, not double"):
        read_lerobot(root)
    meta.write_bytes(b"PAR1 not really")
    with pytest.raises(DemoscrubError, match="file-001.parquet: cannot be read as parquet"):
        read_lerobot(root)


def test_missing_values_are_refused_naming_the_row():
    with pytest.raises(DemoscrubError, match="f: row 1 is missing"):
        column_matrix(pa.array([[1.0, 2.0], None]), "f")
    with pytest.raises(DemoscrubError, match="f: row 1 is missing"):
        column_matrix(pa.array([True, None]), "f")
    with pytest.raises(DemoscrubError, match="f: a list holds a missing value"):
        column_matrix(pa.array([[1.0, None]]), "f")


def test_a_folder_listing_no_episodes_is_refused(tmp_path):
    root = write_v21(tmp_path / "ds")
    (root / "meta" / "episodes.jsonl").write_text("\n")
    with pytest.raises(DemoscrubError, match="episodes.jsonl: lists no episodes"):
        read_lerobot(root)


def test_episode_metadata_text_that_is_not_utf8_is_refused_at_reading(tmp_path):
    root = write_v30(tmp_path / "ds")
    meta = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    pq.write_table(pq.read_table(meta), meta, compression="none")
    meta.write_bytes(meta.read_bytes().replace(b"push", b"pu\xffh"))
    with pytest.raises(DemoscrubError, match="file-000.parquet: cannot be read as parquet: .*UTF8"):
        read_lerobot(root)
