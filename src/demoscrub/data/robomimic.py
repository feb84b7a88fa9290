"""robomimic HDF5 data sets.

Layout: ``data/demo_<i>/obs/<key>`` [T, ...] and ``data/demo_<i>/actions`` [T, k]; filter keys
``mask/<name>`` are arrays of demo names stored as bytes (robomimic's multi-human data encode
operator quality this way: ``better``, ``okay``, ``worse``, ``worse_okay``, ...). demoscrub's
result is one more filter key listing the kept demos, so robomimic trains on it unchanged.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from demoscrub.atomic import atomic_path
from demoscrub.data.demoset import DemoSet
from demoscrub.data.steps import (
    assemble,
    is_image,
    listing,
    reading_hdf5,
    shown,
    split_keys,
    step_matrix,
)
from demoscrub.errors import DemoscrubError


def demo_order(name: str) -> tuple[int, str]:
    """Sort key putting ``demo_2`` before ``demo_10``, as robomimic numbers them."""
    match = re.fullmatch(r"demo_(\d+)", name)
    return (int(match.group(1)) if match else np.iinfo(np.int64).max, name)


@contextlib.contextmanager
def _open(path: Path) -> Iterator[h5py.File]:
    """The file open for reading; whatever h5py raises for damage inside the block names it."""
    if not path.is_file():
        raise DemoscrubError(f"{path}: no such file")
    with reading_hdf5(path), h5py.File(path, "r") as handle:
        yield handle


def _demos(handle: h5py.File, path: Path) -> list[str]:
    data = handle.get("data")
    if not isinstance(data, h5py.Group):
        raise DemoscrubError(f"{path}: no 'data' group; not a robomimic file")
    demos = sorted((k for k in data if isinstance(data[k], h5py.Group)), key=demo_order)
    if not demos:
        raise DemoscrubError(f"{path}: 'data' holds no demos")
    odd = [d for d in demos if not d.isprintable()]
    if odd:
        raise DemoscrubError(f"{path}: demo name {odd[0]!r} holds control characters")
    return demos


def _mask_names(handle: h5py.File) -> list[str]:
    group = handle.get("mask")
    return sorted(group) if isinstance(group, h5py.Group) else []


def _mask(handle: h5py.File, path: Path, name: str) -> list[str]:
    """The demos filter key ``mask/<name>`` lists, stored as bytes."""
    node = handle["mask"][name]
    values = np.asarray(node[()]) if isinstance(node, h5py.Dataset) else None
    where = f"{path}: filter key 'mask/{shown(name)}'"
    if values is None or values.ndim != 1 or values.dtype.kind not in "SUO":
        found = "a group" if values is None else f"{values.dtype} values of shape {values.shape}"
        raise DemoscrubError(f"{where} holds {found}; expected a list of demo names")
    names = values.tolist()
    if not all(isinstance(n, (bytes, str)) for n in names):
        raise DemoscrubError(f"{where} holds entries that are not demo names")
    try:
        return [n.decode() if isinstance(n, bytes) else n for n in names]
    except UnicodeDecodeError as exc:
        raise DemoscrubError(f"{where}: a demo name is not UTF-8 text ({exc})") from exc


def list_masks(path: str | os.PathLike) -> dict[str, list[str]]:
    """The filter keys of a robomimic file and the demos each lists."""
    path = Path(path)
    with _open(path) as handle:
        return {name: _mask(handle, path, name) for name in _mask_names(handle)}


def _low_dim_keys(obs: h5py.Group) -> list[str]:
    return [
        k
        for k in obs
        if isinstance(obs[k], h5py.Dataset) and not is_image(obs[k].shape[1:], obs[k].dtype)
    ]


def _select_demos(
    handle: h5py.File, path: Path, mask: str | None, demos: list[str] | None
) -> list[str]:
    available = _demos(handle, path)
    if mask is not None and demos is not None:
        raise DemoscrubError(f"{path}: give a filter key or a list of demos, not both")
    if mask is not None:
        masks = _mask_names(handle)
        if mask not in masks:
            known = listing(masks) or "none"
            raise DemoscrubError(f"{path}: no filter key 'mask/{mask}'; filter keys are: {known}")
        demos = _mask(handle, path, mask)
        where = f"filter key 'mask/{mask}'"
    else:
        where = "the demo list"
    if demos is None:
        return available
    missing = [d for d in demos if d not in set(available)]
    if missing:
        raise DemoscrubError(
            f"{path}: {where} names demo(s) not under data/: {listing(missing[:5])}; "
            f"demos are {shown(available[0])} .. {shown(available[-1])} ({len(available)})"
        )
    if not demos:
        raise DemoscrubError(f"{path}: {where} names no demos")
    return sorted(set(demos), key=demo_order)


def _obs_group(group: h5py.Group, path: Path, demo: str) -> h5py.Group:
    obs = group.get("obs")
    if not isinstance(obs, h5py.Group):
        raise DemoscrubError(f"{path}: data/{demo} has no 'obs' group")
    return obs


def _read_demo(
    group: h5py.Group, path: Path, demo: str, keys: list[str], action_key: str
) -> tuple[list[np.ndarray], np.ndarray]:
    """The chosen observation arrays and the actions of one demo, as stored."""
    obs = _obs_group(group, path, demo)
    observations = []
    for key in keys:
        if not isinstance(obs.get(key), h5py.Dataset):
            raise DemoscrubError(
                f"{path}: data/{demo}/obs has no key {key!r}; keys are: {listing(obs)}"
            )
        observations.append(obs[key][()])
    if not isinstance(group.get(action_key), h5py.Dataset):
        raise DemoscrubError(
            f"{path}: data/{demo} has no {action_key!r}; it holds: {listing(group)}"
        )
    return observations, group[action_key][()]


def read_robomimic(
    path: str | os.PathLike,
    obs_keys: str | list[str] | None,
    *,
    mask: str | None = None,
    demos: list[str] | None = None,
    action_key: str = "actions",
) -> DemoSet:
    """Read the demos of a robomimic file, states = the chosen observation keys side by side.

    Parameters
    ----------
    obs_keys
        Low-dimensional observation keys, e.g. ``"robot0_eef_pos,robot0_gripper_qpos"``;
        their columns are named ``state.<key>[i]``. Image keys are refused.
    mask
        A filter key under ``mask/`` (e.g. ``worse_okay``) selecting the demos.
    demos
        Demo names to read instead of a filter key; default all, ``demo_0, demo_1, ...``.
    action_key
        Dataset under each demo holding the actions, columns named ``action[i]``.
    """
    path = Path(path)
    keys = split_keys(obs_keys)
    with _open(path) as handle:
        selected = _select_demos(handle, path, mask, demos)
        first = _obs_group(handle["data"][selected[0]], path, selected[0])
        low_dim = _low_dim_keys(first)
        if not keys:
            raise DemoscrubError(
                f"{path}: choose observation keys (--obs-keys); low-dimensional keys are: "
                f"{listing(low_dim)}"
            )
        images = [k for k in keys if isinstance(first.get(k), h5py.Dataset) and k not in low_dim]
        if images:
            obs = first[images[0]]
            raise DemoscrubError(
                f"{path}: observation key {images[0]!r} holds images ({obs.dtype}, "
                f"{obs.shape[1:]} per step); demoscrub needs low-dimensional keys: "
                f"{listing(low_dim)}"
            )
        stored = [
            (demo, *_read_demo(handle["data"][demo], path, demo, keys, action_key))
            for demo in selected
        ]
    blocks = []
    state_names: list[str] = []
    action_names: list[str] = []
    for demo, observations, stored_actions in stored:
        where = f"{path}: data/{demo}"
        parts = [
            step_matrix(values, f"state.{key}", f"{where}/obs/{key}")
            for key, values in zip(keys, observations, strict=True)
        ]
        actions, demo_action_names = step_matrix(stored_actions, "action", f"{where}/{action_key}")
        lengths = {len(m) for m, _ in parts} | {len(actions)}
        if len(lengths) > 1:
            raise DemoscrubError(
                f"{where}: observations and actions have different lengths {sorted(lengths)}"
            )
        demo_state_names = [n for _, part in parts for n in part]
        if blocks and (demo_state_names, demo_action_names) != (state_names, action_names):
            raise DemoscrubError(
                f"{where}: has {len(demo_state_names)} state and {len(demo_action_names)} action "
                f"columns, data/{blocks[0][0]} has {len(state_names)} and {len(action_names)}"
            )
        state_names, action_names = demo_state_names, demo_action_names
        blocks.append((demo, np.hstack([m for m, _ in parts]), actions))
    source = f"{path}" if mask is None else f"{path} [mask/{mask}]"
    return assemble(blocks, state_names, action_names, source)


def write_robomimic_mask(
    src: str | os.PathLike,
    dst: str | os.PathLike | None,
    mask_name: str,
    kept_demos: list[str],
    *,
    in_place: bool = False,
    overwrite: bool = False,
) -> Path:
    """Add filter key ``mask/<mask_name>`` listing ``kept_demos`` to a copy of ``src``.

    The copy is written to ``dst`` atomically; ``src`` is never touched unless ``in_place`` is
    given (then ``dst`` must be None or ``src``, and ``src`` is replaced atomically by the copy
    with the new key). An existing key of that name is refused unless ``overwrite``.

    Returns
    -------
    The path written.
    """
    src = Path(src)
    if in_place:
        if dst is not None and Path(dst).resolve() != src.resolve():
            raise DemoscrubError(f"in-place writing changes {src} itself; give no other output")
        target = src
    else:
        if dst is None:
            raise DemoscrubError(f"{src}: give an output file, or ask for in-place writing")
        target = Path(dst)
        if target.exists() and target.resolve() == src.resolve():
            raise DemoscrubError(f"{target}: output is the input file; ask for in-place writing")
    if not mask_name or "/" in mask_name:
        raise DemoscrubError(f"filter key name {mask_name!r} must be non-empty and have no '/'")
    with _open(src) as handle:
        available = set(_demos(handle, src))
        existing = _mask_names(handle)
        if "mask" in handle and not isinstance(handle["mask"], h5py.Group):
            raise DemoscrubError(f"{src}: 'mask' is an array, not the group of filter keys")
    unknown = [d for d in kept_demos if d not in available]
    if unknown:
        raise DemoscrubError(f"{src}: kept demo(s) not under data/: {listing(unknown[:5])}")
    if len(set(kept_demos)) != len(kept_demos):
        raise DemoscrubError(f"{src}: the kept demos list a demo more than once")
    if not kept_demos:
        raise DemoscrubError(f"{src}: no demos kept; a filter key must list at least one")
    if mask_name in existing and not overwrite:
        raise DemoscrubError(
            f"{src}: filter key 'mask/{mask_name}' exists; choose another name or overwrite it"
        )
    with atomic_path(target) as tmp:
        shutil.copyfile(src, tmp)
        # Damage that reading never touched can still stop h5py writing into the copy.
        with reading_hdf5(src), h5py.File(tmp, "r+") as handle:
            group = handle.require_group("mask")
            if mask_name in group:
                del group[mask_name]
            group.create_dataset(
                mask_name, data=np.array(sorted(kept_demos, key=demo_order), dtype="S")
            )
    return target
