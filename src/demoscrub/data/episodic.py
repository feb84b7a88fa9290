"""Episode-structured data sets (robomimic, LeRobot, Minari) and episode-level results.

Every reader returns a :class:`DemoSet` with one row per time step: ``episodes`` holds the
episode's name or index (``"demo_3"``, ``3``) and ``ids`` are ``"<episode>:<step>"``, so a
demonstration can be traced back to its place in the original file.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from demoscrub.atomic import atomic_path
from demoscrub.data.demoset import DemoSet
from demoscrub.data.io import TABLE_SUFFIXES, read_demoset, unreadable
from demoscrub.errors import DemoscrubError

FORMATS = ("robomimic", "lerobot", "minari", "table")
HDF5_SUFFIXES = (".hdf5", ".h5")


def split_keys(keys: str | list[str] | tuple[str, ...] | None) -> list[str]:
    """Keys given as ``"a,b"`` (the command line) or as a sequence, in order, blanks dropped."""
    if keys is None:
        return []
    if isinstance(keys, str):
        keys = keys.split(",")
    return [k.strip() for k in keys if k.strip()]


def is_image(step_shape: tuple[int, ...], dtype: np.dtype) -> bool:
    """Whether a feature of this per-step shape and dtype is an image (H x W x C or uint8 H x W)."""
    return len(step_shape) >= 3 or (np.dtype(dtype) == np.uint8 and len(step_shape) >= 2)


@contextlib.contextmanager
def reading_hdf5(path: Path) -> Iterator[None]:
    """Turn what h5py raises for a damaged file inside the block into one error naming it.

    Damage makes h5py fail with OSError, RuntimeError, KeyError, ValueError or TypeError,
    depending on which structure it hit and on the first access that touches it; the block
    should only find its way through the file and read arrays, so that none of these is ours.
    """
    try:
        yield
    except DemoscrubError:
        raise
    except Exception as exc:
        raise unreadable(path, "HDF5", exc) from exc


def shown(name: str) -> str:
    """A name read from a file, quoted if it holds a line break or other control character so
    that a message stays on one line."""
    return name if name.isprintable() else repr(name)


def listing(names: Iterable[str]) -> str:
    """Names read from a file, comma-separated, each :func:`shown`."""
    return ", ".join(shown(n) for n in names)


def step_matrix(values: np.ndarray, name: str, where: str) -> tuple[np.ndarray, list[str]]:
    """A per-step feature [T, ...] as a float matrix [T, m] and one column name per entry.

    Scalars are named ``name``, vectors ``name[i]`` and small matrices (e.g. rotations)
    ``name[i,j]``, flattened row-major. ``where`` names the array in messages.
    """
    values = np.asarray(values)
    if values.ndim == 0:
        raise DemoscrubError(f"{where}: a single value, expected one row per step")
    if values.dtype.kind not in "biuf":
        raise DemoscrubError(f"{where}: values of type {values.dtype} are not numbers")
    step_shape = values.shape[1:]
    matrix = values.reshape(len(values), int(np.prod(step_shape))).astype(np.float64)
    if not step_shape:
        return matrix, [name]
    names = [f"{name}[{','.join(map(str, index))}]" for index in np.ndindex(*step_shape)]
    return matrix, names


def episode_ids(episode: object, n_steps: int) -> list[str]:
    """Identifiers ``"<episode>:<step>"`` for the steps of one episode."""
    return [f"{episode}:{step}" for step in range(n_steps)]


def assemble(
    blocks: list[tuple[object, np.ndarray, np.ndarray]],
    state_names: list[str],
    action_names: list[str],
    source: str,
) -> DemoSet:
    """One DemoSet from ``(episode, states [T, d], actions [T, k])`` blocks, in the given order."""
    if not blocks:
        raise DemoscrubError(f"{source}: no episodes selected")
    episodes = np.concatenate([np.full(len(s), e, dtype=object) for e, s, _ in blocks])
    if all(isinstance(e, (int, np.integer)) for e, _, _ in blocks):
        episodes = episodes.astype(np.int64)
    return DemoSet(
        states=np.concatenate([s for _, s, _ in blocks]),
        actions=np.concatenate([a for _, _, a in blocks]),
        state_names=state_names,
        action_names=action_names,
        ids=np.array([i for e, s, _ in blocks for i in episode_ids(e, len(s))]),
        episodes=episodes,
        source=source,
    )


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
    # The format modules import the helpers above, so they are imported here, not at the top.
    from demoscrub.data import lerobot, minari, robomimic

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
    episodes: np.ndarray, influence: np.ndarray, removed_mask: np.ndarray
) -> pd.DataFrame:
    """Per-episode results from per-step ones, episodes in order of first appearance.

    Parameters
    ----------
    episodes
        Episode label of every step [N].
    influence
        Influence of every step on the reference loss [N]; an episode's influence is their sum.
    removed_mask
        Whether every step was removed [N]; an episode counts as removed when all its steps are.

    Returns
    -------
    DataFrame with columns ``episode, n_steps, influence, mean_influence, n_removed, removed,
    rank``; rank 1 is the most negative (most harmful) episode.
    """
    episodes = np.asarray(episodes)
    influence = np.asarray(influence, dtype=np.float64)
    removed_mask = np.asarray(removed_mask, dtype=bool)
    if not len(episodes) == len(influence) == len(removed_mask):
        raise DemoscrubError(
            f"episodes, influence and removed_mask have {len(episodes)}, {len(influence)} and "
            f"{len(removed_mask)} entries; they must have one per step"
        )
    labels, first, group = np.unique(episodes, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    position = np.empty_like(order)
    position[order] = np.arange(len(order))
    group = position[group]
    n_steps = np.bincount(group, minlength=len(labels))
    total = np.bincount(group, weights=influence, minlength=len(labels))
    n_removed = np.bincount(group, weights=removed_mask, minlength=len(labels)).astype(np.int64)
    rank = np.empty(len(labels), dtype=np.int64)
    rank[np.argsort(total, kind="stable")] = np.arange(1, len(labels) + 1)
    return pd.DataFrame(
        {
            "episode": labels[order],
            "n_steps": n_steps,
            "influence": total,
            "mean_influence": total / n_steps,
            "n_removed": n_removed,
            "removed": n_removed == n_steps,
            "rank": rank,
        }
    )


def plot_episode_influence(table: pd.DataFrame, path: str | os.PathLike) -> None:
    """Bar chart of every episode's influence, removed episodes highlighted, written atomically."""
    path = Path(path)
    removed = table["removed"].to_numpy(dtype=bool)
    x = np.arange(len(table))
    figure = Figure(figsize=(max(6.0, 0.25 * len(table)), 4.0), layout="constrained")
    axes = figure.subplots()
    axes.bar(x[~removed], table["influence"].to_numpy()[~removed], color="tab:blue", label="kept")
    axes.bar(x[removed], table["influence"].to_numpy()[removed], color="tab:red", label="removed")
    axes.axhline(0.0, color="black", linewidth=0.8)
    if len(table) <= 40:
        axes.set_xticks(x, [str(e) for e in table["episode"]], rotation=90, fontsize=7)
    axes.set_xlabel("episode")
    axes.set_ylabel("influence on the reference loss")
    axes.set_title("Per-episode influence")
    axes.legend()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format=path.suffix.lstrip(".") or "png", dpi=120)
