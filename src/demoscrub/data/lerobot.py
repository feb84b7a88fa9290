"""LeRobot data sets, format v2.1 and v3.0, from a local folder.

v2.1: ``meta/info.json``, ``meta/episodes.jsonl`` (one line per episode: index, tasks, length),
``meta/tasks.jsonl``, optional ``meta/episodes_stats.jsonl``, and one parquet file per episode at
``info["data_path"]`` (``data/chunk-000/episode_000000.parquet``).
v3.0: ``meta/episodes/chunk-*/file-*.parquet`` (one row per episode with its data file and its
global row range ``dataset_from_index``..``dataset_to_index``), ``meta/tasks.parquet`` and data
files holding many episodes (``data/chunk-000/file-000.parquet``).

Results go back in LeRobot's own terms: the episode indices to delete as a config file for
``lerobot-edit-dataset`` (operation ``delete_episodes``), or a new data set folder without them.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from demoscrub.atomic import write_text
from demoscrub.data.demoset import DemoSet
from demoscrub.data.io import unreadable
from demoscrub.data.steps import assemble, listing, split_keys
from demoscrub.errors import DemoscrubError
from demoscrub.progress import tracked

SUPPORTED_VERSIONS = ("v2.1", "v3.0")
DEFAULT_STATE_KEY = "observation.state"
DEFAULT_ACTION_KEY = "action"
_QUANTILE = re.compile(r"q(\d+)")
@dataclass(frozen=True)
class LeRobotLayout:
    """What a LeRobot folder holds: its ``info.json`` and one metadata row per episode.

    ``episodes`` is the v2.1 ``episodes.jsonl`` as records, or the v3.0 episodes parquet files
    as one pyarrow table, in episode order.
    """

    root: Path
    info: dict
    episodes: list[dict] | pa.Table

    @property
    def version(self) -> str:
        return self.info["codebase_version"]

    @cached_property
    def episode_index(self) -> list[int]:
        if isinstance(self.episodes, pa.Table):
            return [int(e) for e in self.episodes.column("episode_index").to_pylist()]
        return [int(r["episode_index"]) for r in self.episodes]

    @cached_property
    def lengths(self) -> list[int]:
        if isinstance(self.episodes, pa.Table):
            start = self.episodes.column("dataset_from_index").to_numpy()
            stop = self.episodes.column("dataset_to_index").to_numpy()
            return [int(n) for n in stop - start]
        return [int(r["length"]) for r in self.episodes]

    def data_file(self, position: int) -> Path:
        """The parquet file holding the episode at ``position`` in ``episodes``."""
        if isinstance(self.episodes, pa.Table):
            row = self.episodes.slice(position, 1).to_pylist()[0]
            fields = {
                "chunk_index": row["data/chunk_index"],
                "file_index": row["data/file_index"],
            }
        else:
            episode = self.episode_index[position]
            chunks_size = self.info.get("chunks_size", 1000)
            fields = {"episode_chunk": episode // chunks_size, "episode_index": episode}
        try:
            return self.root / self.info["data_path"].format(**fields)
        except (KeyError, IndexError, ValueError, AttributeError, TypeError) as exc:
            raise DemoscrubError(
                f"{self.root / 'meta' / 'info.json'}: data_path {self.info['data_path']!r} "
                f"does not fit the fields {sorted(fields)} of {self.version}: {exc!r}"
            ) from exc

    @property
    def video_keys(self) -> list[str]:
        return [k for k, f in self.info["features"].items() if f.get("dtype") == "video"]


def _read_json(path: Path) -> dict:
    try:
        value = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise unreadable(path, "JSON", exc) from exc
    if not isinstance(value, dict):
        raise DemoscrubError(f"{path}: holds a JSON {type(value).__name__}, expected an object")
    return value


def _read_jsonl(path: Path) -> list[dict]:
    """The objects of a JSON lines file, blank lines skipped."""
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise unreadable(path, "JSON lines", exc) from exc
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            raise DemoscrubError(f"{path}: line {number}: not JSON: {exc}") from exc
        if not isinstance(record, dict):
            raise DemoscrubError(f"{path}: line {number}: expected a JSON object")
        records.append(record)
    return records


def _read_parquet(path: Path, columns: list[str] | None = None) -> pa.Table:
    # pyarrow fails on a damaged file with many exception types, and decodes text only when it
    # is first used (far from here) unless the table is validated in full now.
    try:
        table = pq.read_table(path, columns=columns)
        table.validate(full=True)
    except Exception as exc:
        raise unreadable(path, "parquet", exc) from exc
    return table


def _is_count(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _check_info(info: dict, path: Path) -> None:
    """Refuse an info.json whose entries that reading relies on have the wrong types."""
    for key in ("features", "data_path"):
        if key not in info:
            raise DemoscrubError(f"{path}: no {key!r} entry")
    features = info["features"]
    if not isinstance(features, dict) or not all(isinstance(f, dict) for f in features.values()):
        raise DemoscrubError(f"{path}: 'features' must map each feature to an object")
    if not isinstance(info["data_path"], str):
        raise DemoscrubError(f"{path}: 'data_path' must be a path template (a string)")
    chunks_size = info.get("chunks_size", 1000)
    if not _is_count(chunks_size) or chunks_size == 0:
        raise DemoscrubError(f"{path}: 'chunks_size' {chunks_size!r} is not a positive integer")


def _check_records(records: list[dict], path: Path) -> None:
    seen = set()
    for record in records:
        episode, length = record.get("episode_index"), record.get("length")
        if not (_is_count(episode) and _is_count(length)):
            raise DemoscrubError(
                f"{path}: episode record {json.dumps(record)[:80]} lacks a non-negative integer "
                "'episode_index' and 'length'"
            )
        if episode in seen:
            raise DemoscrubError(f"{path}: episode {episode} is listed more than once")
        seen.add(episode)


def _check_episodes_table(table: pa.Table, columns: list[str], path: Path) -> None:
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise DemoscrubError(f"{path}: episodes metadata lacks column(s) {missing}")
    for name in columns:
        column = table.column(name)
        if not pa.types.is_integer(column.type) or column.null_count:
            raise DemoscrubError(
                f"{path}: episodes metadata column {name!r} must hold integers, not "
                f"{column.type}{' with missing values' if column.null_count else ''}"
            )


def load_layout(root: str | os.PathLike) -> LeRobotLayout:
    """Read the metadata of the LeRobot data set in folder ``root``."""
    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise DemoscrubError(f"{root}: no meta/info.json; not a LeRobot data set folder")
    info = _read_json(info_path)
    version = info.get("codebase_version")
    if version not in SUPPORTED_VERSIONS:
        raise DemoscrubError(
            f"{info_path}: codebase_version {version!r} is not supported; "
            f"supported: {', '.join(SUPPORTED_VERSIONS)}"
        )
    _check_info(info, info_path)
    if version == "v2.1":
        path = root / "meta" / "episodes.jsonl"
        if not path.is_file():
            raise DemoscrubError(f"{root}: no meta/episodes.jsonl")
        records = _read_jsonl(path)
        if not records:
            raise DemoscrubError(f"{path}: lists no episodes")
        _check_records(records, path)
        records.sort(key=lambda r: r["episode_index"])
        return LeRobotLayout(root, info, records)
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise DemoscrubError(f"{root}: no meta/episodes/chunk-*/file-*.parquet")
    needed = [
        "episode_index",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
    ]
    tables = []
    for file in files:
        tables.append(_read_parquet(file))
        _check_episodes_table(tables[-1], needed, file)
    try:
        table = pa.concat_tables(tables)
    except pa.ArrowException as exc:
        raise unreadable(root / "meta" / "episodes", "one table", exc) from exc
    index = table.column("episode_index").to_numpy()
    if not len(index):
        raise DemoscrubError(f"{root}: meta/episodes lists no episodes")
    if len(np.unique(index)) != len(index):
        raise DemoscrubError(f"{root}: meta/episodes lists an episode_index more than once")
    order = pc.sort_indices(table, sort_keys=[("episode_index", "ascending")])
    return LeRobotLayout(root, info, table.take(order))


def list_episodes(root: str | os.PathLike) -> list[int]:
    """The episode indices of a LeRobot data set, ascending."""
    return load_layout(root).episode_index


def _feature_names(layout: LeRobotLayout, key: str, width: int) -> list[str]:
    """Column names from the feature's ``names`` in info.json, else ``key[i]``."""
    names = layout.info["features"][key].get("names")
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    if isinstance(names, list) and len(names) == width and all(isinstance(n, str) for n in names):
        return [f"{key}.{n}" for n in names]
    return [f"{key}[{i}]" for i in range(width)]


def _check_feature(layout: LeRobotLayout, key: str) -> None:
    features = layout.info["features"]
    if key not in features:
        raise DemoscrubError(
            f"{layout.root}: no feature {key!r}; features are: {listing(features)}"
        )
    dtype = features[key].get("dtype")
    if dtype in ("image", "video", "string"):
        numeric = [
            k for k, f in features.items() if f.get("dtype") not in ("image", "video", "string")
        ]
        raise DemoscrubError(
            f"{layout.root}: feature {key!r} holds {dtype}s; demoscrub needs numeric features: "
            f"{listing(numeric)}"
        )


def column_matrix(column: pa.ChunkedArray | pa.Array, where: str) -> np.ndarray:
    """A numeric parquet column (scalars or equal-length lists) as a float matrix [n, m]."""
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if array.null_count:
        row = int(np.flatnonzero(array.is_null().to_numpy(zero_copy_only=False))[0])
        raise DemoscrubError(f"{where}: row {row} is missing")
    if (
        pa.types.is_list(array.type)
        or pa.types.is_large_list(array.type)
        or (pa.types.is_fixed_size_list(array.type))
    ):
        widths = pc.list_value_length(array).to_numpy(zero_copy_only=False)
        if len(widths) and (widths != widths[0]).any():
            row = int(np.flatnonzero(widths != widths[0])[0])
            raise DemoscrubError(f"{where}: row {row} has {widths[row]} entries, not {widths[0]}")
        width = int(widths[0]) if len(widths) else 0
        values = array.flatten()
    else:
        width, values = 1, array
    if not (
        pa.types.is_integer(values.type)
        or pa.types.is_floating(values.type)
        or pa.types.is_boolean(values.type)
    ):
        raise DemoscrubError(f"{where}: values of type {values.type} are not numbers")
    if values.null_count:
        raise DemoscrubError(f"{where}: a list holds a missing value")
    flat = values.to_numpy(zero_copy_only=False).astype(np.float64)
    return flat.reshape(len(array), width)


def _select(layout: LeRobotLayout, episodes: Iterable[int] | None) -> list[int]:
    """Positions in ``layout.episodes`` of the chosen episode indices (all if None)."""
    index = layout.episode_index
    if episodes is None:
        return list(range(len(index)))
    position = {e: p for p, e in enumerate(index)}
    chosen = sorted({int(e) for e in episodes})
    missing = [e for e in chosen if e not in position]
    if missing:
        raise DemoscrubError(
            f"{layout.root}: no episode(s) {missing[:5]}; the data set has {len(index)} episodes "
            f"({index[0]}..{index[-1]})"
        )
    return [position[e] for e in chosen]


def _episode_tables(
    layout: LeRobotLayout, positions: list[int], columns: list[str]
) -> Iterator[tuple[int, pa.Table, str]]:
    """``(episode_index, its rows, file name)`` for the episodes at ``positions``, in order."""
    cache: dict[Path, pa.Table] = {}
    for position in tracked(positions, "reading episodes"):
        episode = layout.episode_index[position]
        path = layout.data_file(position)
        if path not in cache:
            if not path.is_file():
                raise DemoscrubError(f"{path}: data file of episode {episode} is missing")
            cache[path] = _read_parquet(path, [*columns, "episode_index", "index"])
            for name in ("episode_index", "index"):
                column = cache[path].column(name)
                if not pa.types.is_integer(column.type) or column.null_count:
                    raise DemoscrubError(f"{path}: column {name!r} must hold integers")
        table = cache[path]
        if layout.version == "v3.0":
            row = layout.episodes.slice(position, 1).to_pylist()[0]
            index = table.column("index").to_numpy()
            keep = (index >= row["dataset_from_index"]) & (index < row["dataset_to_index"])
            table = table.filter(pa.array(keep))
        else:
            # v2.1 files hold one episode each; nothing else to share them with.
            cache.pop(path)
        found = set(table.column("episode_index").to_pylist())
        if found != {episode} or table.num_rows != layout.lengths[position]:
            raise DemoscrubError(
                f"{path}: episode {episode} should have {layout.lengths[position]} rows of "
                f"episode_index {episode}; found {table.num_rows} rows of {sorted(found)[:5]}"
            )
        yield episode, table, str(path)


def read_lerobot(
    root: str | os.PathLike,
    *,
    obs_keys: str | list[str] | None = None,
    action_key: str | None = None,
    episodes: Iterable[int] | None = None,
) -> DemoSet:
    """Read a LeRobot v2.1 or v3.0 folder, one row per frame.

    Parameters
    ----------
    obs_keys
        Numeric features concatenated into the state; default ``observation.state``. Columns are
        named after the feature's ``names`` in info.json (``observation.state.<name>``), else
        ``observation.state[i]``.
    action_key
        The action feature; default ``action``.
    episodes
        Episode indices to read (e.g. the training or the reference split); default all.
    """
    layout = load_layout(root)
    keys = split_keys(obs_keys) or [DEFAULT_STATE_KEY]
    action = action_key or DEFAULT_ACTION_KEY
    for key in [*keys, action]:
        _check_feature(layout, key)
    blocks = []
    state_names: list[str] = []
    action_names: list[str] = []
    for episode, table, where in _episode_tables(
        layout, _select(layout, episodes), keys + [action]
    ):
        parts = [column_matrix(table.column(k), f"{where}, column {k!r}") for k in keys]
        actions = column_matrix(table.column(action), f"{where}, column {action!r}")
        state_names = [
            n
            for k, m in zip(keys, parts, strict=True)
            for n in _feature_names(layout, k, m.shape[1])
        ]
        action_names = _feature_names(layout, action, actions.shape[1])
        blocks.append((episode, np.hstack(parts), actions))
    return assemble(blocks, state_names, action_names, str(layout.root))


def _removed(layout: LeRobotLayout, removed_episodes: Iterable[int]) -> list[int]:
    removed = sorted({int(e) for e in removed_episodes})
    unknown = sorted(set(removed) - set(layout.episode_index))
    if unknown:
        raise DemoscrubError(f"{layout.root}: no episode(s) {unknown[:5]} to remove")
    if len(removed) == len(layout.episode_index):
        raise DemoscrubError(f"{layout.root}: removing all {len(removed)} episodes leaves nothing")
    return removed


def write_lerobot_removal(
    src: str | os.PathLike,
    removed_episodes: Iterable[int],
    out: str | os.PathLike,
    *,
    repo_id: str | None = None,
) -> str | None:
    """Write the episodes to delete as a ``lerobot-edit-dataset`` config file (JSON).

    The file is an ``EditDatasetConfig`` (``repo_id``, ``root``, ``new_repo_id``, ``operation``
    of type ``delete_episodes`` with ``episode_indices``), run as
    ``lerobot-edit-dataset --config_path=<out>``. ``new_repo_id`` is set so that LeRobot writes a
    new data set instead of moving the original aside.

    With no episode to delete the file is still written, its ``episode_indices`` empty: an older
    run's file at ``out`` must not survive to be run by mistake, and LeRobot refuses to run an
    empty deletion.

    Returns
    -------
    The equivalent ``lerobot-edit-dataset`` command line, None when there is nothing to delete.
    """
    src = Path(src)
    layout = load_layout(src)
    removed = _removed(layout, removed_episodes)
    repo_id = repo_id or f"local/{src.resolve().name}"
    config = {
        "repo_id": repo_id,
        "root": str(src.resolve()),
        "new_repo_id": f"{repo_id}_demoscrub",
        "operation": {"type": "delete_episodes", "episode_indices": removed},
    }
    write_text(out, json.dumps(config, indent=2) + "\n")
    if not removed:
        return None
    return (
        f"lerobot-edit-dataset --repo_id={config['repo_id']} --root={config['root']} "
        f"--new_repo_id={config['new_repo_id']} --operation.type=delete_episodes "
        f"--operation.episode_indices='{removed}'"
    )


def renumber(episode_index: list[int], lengths: list[int], removed: list[int]) -> pd.DataFrame:
    """Where each kept episode goes: old and new episode index, length and new row range.

    Kept episodes keep their order and are numbered 0..M-1; their rows get the global indices
    ``start``..``stop`` (exclusive), contiguous from 0.
    """
    old = np.asarray(episode_index, dtype=np.int64)
    lengths = np.asarray(lengths, dtype=np.int64)
    keep = ~np.isin(old, removed)
    stop = np.cumsum(lengths[keep])
    return pd.DataFrame(
        {
            "position": np.flatnonzero(keep),
            "old": old[keep],
            "new": np.arange(int(keep.sum())),
            "length": lengths[keep],
            "start": stop - lengths[keep],
            "stop": stop,
        }
    )


def remap_splits(splits: dict[str, str], kept: np.ndarray) -> dict[str, str]:
    """Episode ranges ``"a:b"`` of info.json's splits after keeping only episodes ``kept``."""
    kept = np.sort(np.asarray(kept))
    out = {}
    for name, span in splits.items():
        match = re.fullmatch(r"(\d+):(\d+)", str(span))
        if not match:
            raise DemoscrubError(f"info.json split {name!r}: {span!r} is not a range 'a:b'")
        start, stop = np.searchsorted(kept, [int(match.group(1)), int(match.group(2))])
        out[name] = f"{start}:{stop}"
    return out


def column_stats(values: np.ndarray, like: dict) -> dict:
    """LeRobot statistics of a scalar column, the same statistics and nesting as ``like``."""
    values = np.asarray(values, dtype=np.float64)
    computed = {
        "min": values.min(),
        "max": values.max(),
        "mean": values.mean(),
        "std": values.std(),
        "count": len(values),
    }
    out = {}
    for stat, old in like.items():
        match = _QUANTILE.fullmatch(stat)
        value = np.quantile(values, int(match.group(1)) / 100) if match else computed[stat]
        out[stat] = np.full(np.shape(old), value).tolist()
    return out


def pool_stats(per_episode: list[dict]) -> dict:
    """Statistics of a feature over several episodes from each episode's statistics.

    min, max, mean, std and count are exact (pooled mean and variance); quantiles ``qNN`` are
    count-weighted means of the episodes' quantiles, an approximation.
    """
    counts = np.array(
        [np.asarray(s["count"], dtype=np.float64).reshape(-1)[0] for s in per_episode]
    )
    total = counts.sum()

    def weighted(stat: str) -> np.ndarray:
        stacked = np.stack([np.asarray(s[stat], dtype=np.float64) for s in per_episode])
        weights = counts.reshape((-1,) + (1,) * (stacked.ndim - 1))
        return (stacked * weights).sum(axis=0) / total

    out = {}
    for stat in per_episode[0]:
        stacked = np.stack([np.asarray(s[stat], dtype=np.float64) for s in per_episode])
        if stat == "min":
            out[stat] = stacked.min(axis=0)
        elif stat == "max":
            out[stat] = stacked.max(axis=0)
        elif stat == "count":
            out[stat] = np.array([int(round(total))])
        elif stat == "mean" or _QUANTILE.fullmatch(stat):
            out[stat] = weighted(stat)
        elif stat == "std":
            mean = weighted("mean")
            means = np.stack([np.asarray(s["mean"], dtype=np.float64) for s in per_episode])
            weights = counts.reshape((-1,) + (1,) * (means.ndim - 1))
            variance = ((stacked**2 + (means - mean) ** 2) * weights).sum(axis=0) / total
            out[stat] = np.sqrt(variance)
    return {k: v.tolist() for k, v in out.items()}


@contextlib.contextmanager
def _staged_folder(target: Path, src: Path) -> Iterator[Path]:
    """A temporary folder beside ``target``, renamed onto it if the block succeeds."""
    if target.resolve() == src.resolve() or src.resolve() in target.resolve().parents:
        raise DemoscrubError(f"{target}: output folder must be outside the input {src}")
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise DemoscrubError(f"{target}: exists and is not an empty folder; choose a new one")
    target.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        yield stage
        if target.exists():
            target.rmdir()
        os.replace(stage, target)
    finally:
        if stage.exists():
            shutil.rmtree(stage)


def _replace_column(table: pa.Table, name: str, values: np.ndarray | list) -> pa.Table:
    position = table.schema.get_field_index(name)
    if position < 0:
        raise DemoscrubError(f"data file lacks the {name!r} column LeRobot requires")
    field = table.schema.field(position)
    return table.set_column(position, field, pa.array(values).cast(field.type, safe=False))


def _updated_info(layout: LeRobotLayout, plan: pd.DataFrame) -> dict:
    info = dict(layout.info)
    info["total_episodes"] = len(plan)
    info["total_frames"] = int(plan["length"].sum())
    if "splits" in info:
        info["splits"] = remap_splits(info["splits"], plan["old"].to_numpy())
    if layout.version == "v2.1":
        chunks_size = int(info.get("chunks_size", 1000))
        info["total_chunks"] = -(-len(plan) // chunks_size)
        info["total_videos"] = len(plan) * len(layout.video_keys)
    return info


def _write_v21(layout: LeRobotLayout, plan: pd.DataFrame, stage: Path) -> None:
    chunks_size = int(layout.info.get("chunks_size", 1000))
    meta = layout.root / "meta"
    (stage / "meta").mkdir()
    for row in tracked(list(plan.itertuples()), "writing episodes"):
        table = pq.read_table(layout.data_file(row.position))
        table = _replace_column(table, "episode_index", np.full(table.num_rows, row.new))
        table = _replace_column(table, "index", np.arange(row.start, row.stop))
        new_chunk, old_chunk = row.new // chunks_size, row.old // chunks_size
        target = stage / layout.info["data_path"].format(
            episode_chunk=new_chunk, episode_index=row.new
        )
        target.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, target)
        for key in layout.video_keys:
            video = layout.root / layout.info["video_path"].format(
                episode_chunk=old_chunk, video_key=key, episode_index=row.old
            )
            if not video.is_file():
                raise DemoscrubError(f"{video}: video of episode {row.old} is missing")
            copy = stage / layout.info["video_path"].format(
                episode_chunk=new_chunk, video_key=key, episode_index=row.new
            )
            copy.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(video, copy)
    records = [
        dict(layout.episodes[p], episode_index=int(n))
        for p, n in zip(plan["position"], plan["new"], strict=True)
    ]
    _write_jsonl(stage / "meta" / "episodes.jsonl", records)
    if (meta / "episodes_stats.jsonl").is_file():
        by_episode = {r["episode_index"]: r for r in _read_jsonl(meta / "episodes_stats.jsonl")}
        stats = []
        for row in plan.itertuples():
            if row.old not in by_episode:
                raise DemoscrubError(f"{meta / 'episodes_stats.jsonl'}: no episode {row.old}")
            episode_stats = dict(by_episode[row.old]["stats"])
            if "episode_index" in episode_stats:
                episode_stats["episode_index"] = column_stats(
                    np.full(row.length, row.new), episode_stats["episode_index"]
                )
            if "index" in episode_stats:
                episode_stats["index"] = column_stats(
                    np.arange(row.start, row.stop), episode_stats["index"]
                )
            stats.append({"episode_index": int(row.new), "stats": episode_stats})
        _write_jsonl(stage / "meta" / "episodes_stats.jsonl", stats)
        if (meta / "stats.json").is_file():
            shared = set.intersection(*(set(s["stats"]) for s in stats))
            per_feature = {k: [s["stats"][k] for s in stats] for k in sorted(shared)}
            _write_json(
                stage / "meta" / "stats.json", {k: pool_stats(v) for k, v in per_feature.items()}
            )
    if (meta / "tasks.jsonl").is_file():
        shutil.copyfile(meta / "tasks.jsonl", stage / "meta" / "tasks.jsonl")


def _write_v30(layout: LeRobotLayout, plan: pd.DataFrame, stage: Path) -> None:
    if layout.video_keys:
        raise DemoscrubError(
            f"{layout.root}: v3.0 videos hold many episodes and would need re-encoding; write the "
            "removal file instead and run lerobot-edit-dataset on it"
        )
    episodes = layout.episodes.take(pa.array(plan["position"].to_numpy()))
    old_start = episodes.column("dataset_from_index").to_numpy()
    offset = dict(zip(plan["old"], plan["start"].to_numpy() - old_start, strict=True))
    new_index = dict(zip(plan["old"], plan["new"], strict=True))
    files = {layout.data_file(p) for p in plan["position"]}
    for path in tracked(sorted(files), "writing data files"):
        table = pq.read_table(path)
        old = table.column("episode_index").to_numpy()
        table = table.filter(pa.array(np.isin(old, plan["old"].to_numpy())))
        old = table.column("episode_index").to_numpy()
        index = table.column("index").to_numpy() + np.array(
            [offset[e] for e in old], dtype=np.int64
        )
        table = _replace_column(table, "episode_index", np.array([new_index[e] for e in old]))
        table = _replace_column(table, "index", index)
        target = stage / path.relative_to(layout.root)
        target.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, target)
    episodes = _replace_column(episodes, "episode_index", plan["new"].to_numpy())
    episodes = _replace_column(episodes, "dataset_from_index", plan["start"].to_numpy())
    episodes = _replace_column(episodes, "dataset_to_index", plan["stop"].to_numpy())
    # All kept episodes' metadata go into one file, so the pointers to it are reset.
    for name in ("meta/episodes/chunk_index", "meta/episodes/file_index"):
        if name in episodes.column_names:
            episodes = _replace_column(episodes, name, np.zeros(len(plan), dtype=np.int64))
    # Per-episode statistics of the renumbered columns change with them.
    for feature in ("episode_index", "index"):
        for name in [c for c in episodes.column_names if c.startswith(f"stats/{feature}/")]:
            stat = name.rsplit("/", 1)[1]
            values = []
            old_values = episodes.column(name).to_pylist()
            for row, old_value in zip(plan.itertuples(), old_values, strict=True):
                column = (
                    np.full(row.length, row.new)
                    if feature == "episode_index"
                    else np.arange(row.start, row.stop)
                )
                values.append(column_stats(column, {stat: old_value})[stat])
            episodes = _replace_column(episodes, name, values)
    target = stage / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    target.parent.mkdir(parents=True)
    pq.write_table(episodes, target)
    meta = layout.root / "meta"
    if (meta / "stats.json").is_file():
        pooled = {}
        features = sorted(
            {c.split("/")[1] for c in episodes.column_names if c.startswith("stats/")}
        )
        for feature in features:
            prefix = f"stats/{feature}/"
            stat_columns = [c for c in episodes.column_names if c.startswith(prefix)]
            rows = [
                {c.removeprefix(prefix): episodes.column(c)[i].as_py() for c in stat_columns}
                for i in range(len(plan))
            ]
            pooled[feature] = pool_stats(rows)
        _write_json(stage / "meta" / "stats.json", pooled)
    if (meta / "tasks.parquet").is_file():
        shutil.copyfile(meta / "tasks.parquet", stage / "meta" / "tasks.parquet")


def _write_json(path: Path, value: dict) -> None:
    path.write_text(json.dumps(value, indent=4) + "\n")


def _write_jsonl(path: Path, records: list[dict]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def write_lerobot_without(
    src: str | os.PathLike, removed_episodes: Iterable[int], out_dir: str | os.PathLike
) -> Path:
    """Write a new LeRobot data set folder: ``src`` without ``removed_episodes``.

    Kept episodes keep their order and are renumbered 0..M-1 (``episode_index``; the global
    ``index`` restarts at 0); info.json's totals and splits, the episode metadata, per-episode
    statistics (for ``episode_index`` and ``index``) and the pooled ``stats.json`` are updated.
    v2.1 videos (one file per episode) are copied; v3.0 folders with videos are refused.
    ``out_dir`` must be new or empty and appears only when complete; ``src`` is only read.
    """
    src = Path(src)
    layout = load_layout(src)
    plan = renumber(layout.episode_index, layout.lengths, _removed(layout, removed_episodes))
    out_dir = Path(out_dir)
    with _staged_folder(out_dir, src) as stage:
        if layout.version == "v2.1":
            _write_v21(layout, plan, stage)
        else:
            _write_v30(layout, plan, stage)
        _write_json(stage / "meta" / "info.json", _updated_info(layout, plan))
    return out_dir
