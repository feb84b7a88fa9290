"""The paths a command reads and writes, checked together before any work.

Every command declares its files with :class:`Input` and :class:`Output` and is a
:class:`Command`, so one check guards them all: no output is an input (the same file after
resolving links, or inside an input folder), no two outputs coincide, each output's suffix is one
its writer knows, and its folder can be written.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

import click

from demoscrub.errors import DemoscrubError


class Input(click.Path):
    """A file or folder the command reads."""


class Output(click.Path):
    """A file (or, with ``folder=True``, a folder) the command writes."""

    def __init__(
        self, *, folder: bool = False, suffixes: Iterable[str] | None = None, path_type=None
    ) -> None:
        super().__init__(dir_okay=folder, file_okay=not folder, path_type=path_type)
        self.folder = folder
        self.suffixes = None if suffixes is None else tuple(suffixes)


def _label(param: click.Parameter) -> str:
    if isinstance(param, click.Argument):
        return param.human_readable_name
    return max(param.opts, key=len)


def same_path(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` name one file: equal after resolving links, or the same inode."""
    if a.resolve() == b.resolve():
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _inside(path: Path, folder: Path) -> bool:
    return folder.is_dir() and path.resolve().is_relative_to(folder.resolve())


def _writable_folder(path: Path) -> Path:
    """The nearest existing folder above ``path``, checked by creating a nameless file in it."""
    folder = path.parent
    while not folder.exists():
        folder = folder.parent
    if not folder.is_dir():
        raise DemoscrubError(f"cannot write {path}: {folder} is not a folder")
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise DemoscrubError(f"cannot write {path}: {exc.strerror or exc}") from exc
    return folder


def check_paths(inputs: dict[str, Path], outputs: dict[str, tuple[Path, Output]]) -> None:
    """Refuse outputs that would overwrite an input or each other, or that cannot be written.

    Parameters
    ----------
    inputs
        The command's input paths by the label a user typed (``TRAIN``, ``--policy``).
    outputs
        The output paths by label, each with its :class:`Output` type.
    """
    for label, (path, kind) in outputs.items():
        for source, read in inputs.items():
            overwrites = same_path(path, read) or _inside(path, read)
            if overwrites or (kind.folder and _inside(read, path)):
                raise DemoscrubError(
                    f"{label} {path} would overwrite the input {source} ({read}); demoscrub "
                    "never overwrites an input: choose another path"
                )
        if kind.folder:
            if path.exists() and (not path.is_dir() or any(path.iterdir())):
                raise DemoscrubError(f"{label} {path}: exists and is not an empty folder")
        elif path.is_dir():
            raise DemoscrubError(f"{label} {path}: is a folder, expected a file")
        if kind.suffixes is not None and path.suffix.lower() not in kind.suffixes:
            raise DemoscrubError(
                f"{label} {path}: unknown suffix {path.suffix or '(none)'!r}; expected one of "
                f"{', '.join(kind.suffixes)}"
            )
        _writable_folder(path)
    labels = list(outputs)
    for i, first in enumerate(labels):
        for second in labels[i + 1:]:
            a, b = outputs[first][0], outputs[second][0]
            if same_path(a, b) or _inside(a, b) or _inside(b, a):
                raise DemoscrubError(
                    f"{first} and {second} are both {a}; give every output its own path"
                )


class Command(click.Command):
    """A command whose :class:`Input` and :class:`Output` paths are checked before it runs."""

    def invoke(self, ctx: click.Context):
        inputs, outputs = {}, {}
        for param in self.params:
            value = ctx.params.get(param.name)
            if value is None or value == "":
                continue
            if isinstance(param.type, Output):
                outputs[_label(param)] = (Path(value), param.type)
            elif isinstance(param.type, Input):
                inputs[_label(param)] = Path(value)
        check_paths(inputs, outputs)
        return super().invoke(ctx)
