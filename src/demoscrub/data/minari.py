"""Minari data sets: ``data/main_data.hdf5`` with groups ``episode_<id>``.

Each episode holds ``observations`` [T + 1, ...] and ``actions`` [T, ...] (either may be a group
of keys for dict spaces). Minari records the observation after the last action too; that final
observation has no action to pair with, so it is dropped: step t is (o_t, a_t), t = 0..T-1.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import h5py
import numpy as np

from demoscrub.atomic import write_text
from demoscrub.data.demoset import DemoSet
from demoscrub.data.steps import (
    assemble,
    is_image,
    listing,
    reading_hdf5,
    split_keys,
    step_matrix,
)
from demoscrub.errors import DemoscrubError


def main_data_path(path: str | os.PathLike) -> Path:
    """The ``main_data.hdf5`` of a Minari data set folder, or ``path`` itself if it is the file."""
    path = Path(path)
    file = path / "data" / "main_data.hdf5" if path.is_dir() else path
    if not file.is_file():
        raise DemoscrubError(f"{path}: no Minari data file (expected data/main_data.hdf5)")
    return file


def _episodes(handle: h5py.File, file: Path) -> dict[int, str]:
    """Episode id -> its group's name, ascending."""
    found: dict[int, str] = {}
    for key in handle:
        match = re.fullmatch(r"episode_(\d+)", key)
        if not match:
            continue
        episode = int(match.group(1))
        if episode in found:
            raise DemoscrubError(f"{file}: groups {found[episode]} and {key} are one episode")
        found[episode] = key
    if not found:
        raise DemoscrubError(f"{file}: no episode_<id> groups; not a Minari data file")
    return dict(sorted(found.items()))


def list_episodes(path: str | os.PathLike) -> list[int]:
    """The episode ids of a Minari data set, ascending."""
    file = main_data_path(path)
    with reading_hdf5(file), h5py.File(file, "r") as handle:
        return list(_episodes(handle, file))


def _leaf_keys(group: h5py.Group) -> list[str]:
    keys: list[str] = []
    group.visititems(
        lambda name, node: keys.append(name) if isinstance(node, h5py.Dataset) else None
    )
    return keys


def _feature(
    node: h5py.Dataset | h5py.Group, keys: list[str], what: str, prefix: str, where: str
) -> list[tuple[np.ndarray, str, str]]:
    """The chosen parts of an observation or action node: ``(values, column name, where)``."""
    if isinstance(node, h5py.Dataset):
        if keys:
            raise DemoscrubError(f"{where}/{what} is one array, not a dict; give no keys for it")
        selected = [(node, prefix, f"{where}/{what}")]
    else:
        known = _leaf_keys(node)
        if not keys:
            raise DemoscrubError(f"{where}/{what} is a dict; choose keys from: {listing(known)}")
        missing = [k for k in keys if k not in known]
        if missing:
            raise DemoscrubError(
                f"{where}/{what} has no key {missing[0]!r}; keys are: {listing(known)}"
            )
        selected = [(node[k], f"{prefix}.{k}", f"{where}/{what}/{k}") for k in keys]
    parts = []
    for dataset, name, place in selected:
        if is_image(dataset.shape[1:], dataset.dtype):
            raise DemoscrubError(
                f"{where}/{what}: {name!r} holds images ({dataset.dtype}, {dataset.shape[1:]} "
                "per step); demoscrub needs low-dimensional observations"
            )
        parts.append((dataset[()], name, place))
    return parts


def _read_episode(
    handle: h5py.File, key: str, where: str, keys: list[str], action_keys: list[str]
) -> tuple[list[tuple[np.ndarray, str, str]], list[tuple[np.ndarray, str, str]]]:
    """The chosen observation and action arrays of one episode, as stored."""
    group = handle[key]
    if not isinstance(group, h5py.Group):
        raise DemoscrubError(f"{where} is an array, not an episode group")
    for part in ("observations", "actions"):
        if not isinstance(group.get(part), (h5py.Group, h5py.Dataset)):
            raise DemoscrubError(f"{where} has no {part!r}; it holds: {listing(group)}")
    return (
        _feature(group["observations"], keys, "observations", "state", where),
        _feature(group["actions"], action_keys, "actions", "action", where),
    )


def _matrices(parts: list[tuple[np.ndarray, str, str]]) -> tuple[list[np.ndarray], list[str]]:
    matrices = [step_matrix(values, name, place) for values, name, place in parts]
    return [m for m, _ in matrices], [n for _, names in matrices for n in names]


def read_minari(
    path: str | os.PathLike,
    *,
    obs_keys: str | list[str] | None = None,
    action_key: str | None = None,
    episodes: list[int] | None = None,
) -> DemoSet:
    """Read a Minari data set (folder or ``main_data.hdf5``), the last observation dropped.

    Parameters
    ----------
    obs_keys
        Keys of dict observations (nested keys as ``"a/b"``), columns ``state.<key>[i]``;
        plain array observations are columns ``state[i]``.
    action_key
        Key of dict actions; plain array actions are columns ``action[i]``.
    episodes
        Episode ids to read; default all, ascending.
    """
    file = main_data_path(path)
    keys = split_keys(obs_keys)
    action_keys = split_keys(action_key)
    with reading_hdf5(file), h5py.File(file, "r") as handle:
        available = _episodes(handle, file)
        if episodes is None:
            selected = list(available)
        else:
            missing = sorted(set(episodes) - set(available))
            if missing:
                ids = list(available)
                raise DemoscrubError(
                    f"{file}: no episode(s) {missing[:5]}; ids are {ids[0]}..{ids[-1]}"
                )
            selected = sorted(set(episodes))
        stored = []
        for episode in selected:
            where = f"{file}: {available[episode]}"
            parts = _read_episode(handle, available[episode], where, keys, action_keys)
            stored.append((episode, where, *parts))
    blocks = []
    state_names: list[str] = []
    action_names: list[str] = []
    for episode, where, stored_observations, stored_actions in stored:
        observations, episode_state_names = _matrices(stored_observations)
        actions, episode_action_names = _matrices(stored_actions)
        n_steps = {len(m) for m in actions}
        n_obs = {len(m) for m in observations}
        if len(n_steps) > 1 or n_obs != {next(iter(n_steps)) + 1}:
            raise DemoscrubError(
                f"{where}: expected one more observation than actions, found "
                f"{sorted(n_obs)} observations and {sorted(n_steps)} actions"
            )
        names = (episode_state_names, episode_action_names)
        if blocks and names != (state_names, action_names):
            raise DemoscrubError(
                f"{where}: has {len(names[0])} state and {len(names[1])} action columns, "
                f"episode {blocks[0][0]} has {len(state_names)} and {len(action_names)}"
            )
        state_names, action_names = names
        blocks.append((episode, np.hstack([m[:-1] for m in observations]), np.hstack(actions)))
    return assemble(blocks, state_names, action_names, str(file))


def write_kept_episodes(path: str | os.PathLike, kept: list[int], out: str | os.PathLike) -> Path:
    """Write the ids of the kept episodes of Minari data set ``path`` to ``out`` as a JSON list.

    The list feeds Minari directly, e.g.
    ``dataset.iterate_episodes(episode_indices=json.load(open(out)))``.
    """
    available = set(list_episodes(path))
    kept = sorted(int(e) for e in kept)
    unknown = [e for e in kept if e not in available]
    if unknown:
        raise DemoscrubError(f"{path}: kept episode(s) {unknown[:5]} are not in the data set")
    if len(set(kept)) != len(kept):
        raise DemoscrubError(f"{path}: the kept episodes list an episode more than once")
    out = Path(out)
    write_text(out, json.dumps(kept) + "\n")
    return out
