"""Building blocks of the episodic readers: a DemoSet from per-episode arrays, with the names,
identifiers and messages every format shares."""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from demoscrub.data.demoset import DemoSet
from demoscrub.data.io import unreadable
from demoscrub.errors import DemoscrubError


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
