"""Episode-structured data sets (robomimic, LeRobot, Minari) and episode-level results.

Every reader returns a :class:`DemoSet` with one row per time step: ``episodes`` holds the
episode's name or index (``"demo_3"``, ``3``) and ``ids`` are ``"<episode>:<step>"``, so a
demonstration can be traced back to its place in the original file.
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from demoscrub.atomic import Staging, atomic_path
from demoscrub.data import lerobot, minari, robomimic
from demoscrub.data.demoset import DemoSet
from demoscrub.data.io import TABLE_SUFFIXES, read_demoset, write_demoset
from demoscrub.data.steps import reading_hdf5
from demoscrub.errors import DemoscrubError

HDF5_SUFFIXES = (".hdf5", ".h5")


def detect_format(path: str | os.PathLike) -> str:
    """Which layout ``path`` holds: ``"robomimic"``, ``"lerobot"``, ``"minari"`` or ``"table"``.

    A folder with ``meta/info.json`` is LeRobot, a folder with ``data/main_data.hdf5`` is
    Minari; an HDF5 file is robomimic when it has ``data/demo_*`` groups and Minari when it has
    top-level ``episode_*`` groups; CSV, Parquet and NPZ files are tables.
    """
    path = Path(path)
    if not path.exists():
        raise DemoscrubError(f"{path}: no such file or folder")
    if path.is_dir():
        if (path / "meta" / "info.json").is_file():
            return "lerobot"
        if (path / "data" / "main_data.hdf5").is_file():
            return "minari"
        raise DemoscrubError(
            f"{path}: folder is neither a LeRobot data set (meta/info.json) "
            "nor a Minari data set (data/main_data.hdf5)"
        )
    suffix = path.suffix.lower()
    if suffix in TABLE_SUFFIXES:
        return "table"
    if suffix not in HDF5_SUFFIXES:
        raise DemoscrubError(
            f"{path}: unknown format {suffix!r}; expected an HDF5 file, a LeRobot or Minari "
            f"folder, or one of {', '.join(TABLE_SUFFIXES)}"
        )
    with reading_hdf5(path), h5py.File(path, "r") as handle:
        top = sorted(handle.keys())
        data = handle.get("data")
        if isinstance(data, h5py.Group) and any(k.startswith("demo_") for k in data):
            return "robomimic"
    if any(k.startswith("episode_") for k in top):
        return "minari"
    raise DemoscrubError(
        f"{path}: HDF5 file has neither data/demo_* (robomimic) nor episode_* (Minari) groups; "
        f"top-level keys are {top[:8]}"
    )


def read_episodic(
    path: str | os.PathLike,
    *,
    obs_keys: str | list[str] | None = None,
    action_key: str | None = None,
    mask: str | None = None,
    episodes: list | None = None,
) -> DemoSet:
    """Read any supported layout into a DemoSet, one row per time step.

    Parameters
    ----------
    obs_keys
        Observation keys concatenated into the state, in order (robomimic: required; LeRobot:
        default ``observation.state``; Minari: needed for dict observations; table: state
        column patterns).
    action_key
        Action key (robomimic ``actions``, LeRobot ``action``, Minari key of dict actions;
        table: action column patterns).
    mask
        robomimic filter key under ``mask/`` selecting the demos.
    episodes
        Episodes to keep: demo names (robomimic), episode indices (LeRobot, Minari) or values of
        the ``episode`` column (table).
    """
    fmt = detect_format(path)
    if mask is not None and fmt != "robomimic":
        raise DemoscrubError(f"{path}: filter keys (--mask) exist only in robomimic files")
    if fmt == "robomimic":
        demos = robomimic.read_robomimic(
            path, obs_keys, mask=mask, demos=episodes, action_key=action_key or "actions"
        )
    elif fmt == "lerobot":
        demos = lerobot.read_lerobot(
            path, obs_keys=obs_keys, action_key=action_key, episodes=episodes
        )
    elif fmt == "minari":
        demos = minari.read_minari(
            path, obs_keys=obs_keys, action_key=action_key, episodes=episodes
        )
    if fmt != "table":
        demos.layout = fmt
        return demos
    table = read_demoset(path, state_cols=obs_keys, action_cols=action_key)
    if episodes is None:
        return table
    if table.episodes is None:
        raise DemoscrubError(f"{path}: selecting episodes needs an 'episode' column")
    missing = sorted(set(episodes) - set(table.episodes.tolist()), key=str)
    if missing:
        raise DemoscrubError(f"{path}: no episode {missing[0]!r} in the 'episode' column")
    return table.subset(np.isin(table.episodes, list(episodes)))


def episode_table(
    episodes: np.ndarray, scores: np.ndarray, removed_mask: np.ndarray
) -> pd.DataFrame:
    """Per-episode results from per-step ones, episodes in order of first appearance.

    Parameters
    ----------
    episodes
        Episode label of every step [N].
    scores
        The detector's signed score of every step [N] (the influence with ``paper``); an
        episode's score is their sum.
    removed_mask
        Whether every step was removed [N]; an episode counts as removed when all its steps are.

    Returns
    -------
    DataFrame with columns ``episode, n_steps, score, mean_score, n_removed, removed, rank``;
    rank 1 is the most negative (most harmful) episode.
    """
    episodes = np.asarray(episodes)
    scores = np.asarray(scores, dtype=np.float64)
    removed_mask = np.asarray(removed_mask, dtype=bool)
    if not len(episodes) == len(scores) == len(removed_mask):
        raise DemoscrubError(
            f"episodes, scores and removed_mask have {len(episodes)}, {len(scores)} and "
            f"{len(removed_mask)} entries; they must have one per step"
        )
    group, labels = pd.factorize(episodes)
    n_steps = np.bincount(group, minlength=len(labels))
    total = np.bincount(group, weights=scores, minlength=len(labels))
    n_removed = np.bincount(group, weights=removed_mask, minlength=len(labels)).astype(np.int64)
    rank = np.empty(len(labels), dtype=np.int64)
    rank[np.argsort(total, kind="stable")] = np.arange(1, len(labels) + 1)
    return pd.DataFrame(
        {
            "episode": np.asarray(labels),
            "n_steps": n_steps,
            "score": total,
            "mean_score": total / n_steps,
            "n_removed": n_removed,
            "removed": n_removed == n_steps,
            "rank": rank,
        }
    )


def plot_episode_influence(table: pd.DataFrame, path: str | os.PathLike) -> None:
    """Bar chart of every episode's score, removed episodes highlighted, written atomically."""
    path = Path(path)
    removed = table["removed"].to_numpy(dtype=bool)
    x = np.arange(len(table))
    figure = Figure(figsize=(max(6.0, 0.25 * len(table)), 4.0), layout="constrained")
    axes = figure.subplots()
    axes.bar(x[~removed], table["score"].to_numpy()[~removed], color="tab:blue", label="kept")
    axes.bar(x[removed], table["score"].to_numpy()[removed], color="tab:red", label="removed")
    axes.axhline(0.0, color="black", linewidth=0.8)
    if len(table) <= 40:
        axes.set_xticks(x, [str(e) for e in table["episode"]], rotation=90, fontsize=7)
    axes.set_xlabel("episode")
    axes.set_ylabel("score (positive helpful, negative bad)")
    axes.set_title("Per-episode score")
    axes.legend()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format=path.suffix.lstrip(".") or "png", dpi=120)


def write_decision(
    path: str | os.PathLike,
    train: DemoSet,
    kept_rows: np.ndarray,
    staging: Staging,
    out: str | None,
    *,
    in_place: bool = False,
    mask_name: str = "demoscrub_kept",
    out_dataset: str | None = None,
) -> list[str]:
    """Write what is kept of the set at ``path`` (read as ``train``) in the set's own form,
    through ``staging``: a table holds the kept rows; a robomimic file gets a filter key
    (``in_place`` adds it to ``path`` itself, atomically, so it must come last); a LeRobot data
    set a removal file and a new folder; a Minari data set the kept ids. Returns what was
    written."""
    fmt = train.layout
    if fmt == "table":
        write_demoset(train.subset(kept_rows), staging.file(out))
        return [str(out)]
    episodes = np.asarray(train.episodes)
    kept = _unique_in_order(episodes[kept_rows])
    removed = [e for e in _unique_in_order(episodes) if e not in set(kept)]
    written = []
    if fmt == "robomimic":
        robomimic.write_robomimic_mask(
            path,
            None if in_place else staging.file(out),
            mask_name,
            [str(e) for e in kept],
            in_place=in_place,
        )
        target = path if in_place else out
        written.append(f"{target} (filter key mask/{mask_name}: {len(kept)} demos)")
    elif fmt == "lerobot":
        if out:
            command = lerobot.write_lerobot_removal(
                path, [int(e) for e in removed], staging.file(out)
            )
            written.append(f"{out} (episodes to delete; run: {command})" if command else
                           f"{out} (no episode to delete: nothing to run)")
        if out_dataset:
            lerobot.write_lerobot_without(
                path, [int(e) for e in removed], staging.folder(out_dataset)
            )
            written.append(f"{out_dataset} (new data set without {len(removed)} episodes)")
    elif fmt == "minari":
        minari.write_kept_episodes(path, [int(e) for e in kept], staging.file(out))
        written.append(f"{out} (kept episode ids)")
    return written


def _unique_in_order(values: np.ndarray) -> list:
    return [v.item() if hasattr(v, "item") else v for v in pd.unique(np.asarray(values))]


#: The suffixes ``clean --out`` may have for each layout.
OUT_SUFFIXES = {
    "table": (".csv", ".parquet", ".pq", ".npz"),
    "robomimic": (".hdf5", ".h5"),
    "lerobot": (".json",),
    "minari": (".json",),
}


def check_out_suffix(fmt: str, out: str | None) -> None:
    """Refuse a ``clean --out`` whose suffix the layout's writer cannot write, before any work."""
    if out is None:
        return
    suffix = Path(out).suffix.lower()
    if suffix not in OUT_SUFFIXES[fmt]:
        raise DemoscrubError(
            f"--out {out}: a {fmt} result is written as {' or '.join(OUT_SUFFIXES[fmt])}, "
            f"not {suffix or '(no suffix)'!r}"
        )
