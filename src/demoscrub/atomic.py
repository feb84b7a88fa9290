"""Atomic output: write to temporary paths beside the targets, then rename them onto the targets.

Temporary paths are named ``.<target>.demoscrub-<pid>-<random>.part<suffix>``: a run that is
killed outright (SIGKILL) leaves one behind, and the next run writing into that folder removes the
ones whose process is gone. Nothing else is ever removed.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from demoscrub.errors import DemoscrubError

_TEMPORARY = re.compile(r"^\..+\.demoscrub-(\d+)-[a-z0-9_]+\.part(\.[^./]*)?$")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def is_temporary(name: str) -> bool:
    """Whether ``name`` is a temporary file or folder that demoscrub writes outputs through."""
    return _TEMPORARY.match(name) is not None


def remove_stale(folder: str | os.PathLike) -> list[Path]:
    """Remove the temporary outputs in ``folder`` left by demoscrub runs that no longer exist."""
    removed = []
    with contextlib.suppress(OSError), os.scandir(folder) as entries:
        for entry in entries:
            match = _TEMPORARY.match(entry.name)
            if match is None or _alive(int(match.group(1))):
                continue
            with contextlib.suppress(OSError):
                if entry.is_dir(follow_symlinks=False):
                    shutil.rmtree(entry.path)
                else:
                    os.unlink(entry.path)
                removed.append(Path(entry.path))
    return removed


def _create_parents(folder: Path) -> list[Path]:
    """Create ``folder`` and its missing parents; return the ones created, deepest first."""
    created = []
    while not folder.exists():
        created.append(folder)
        folder = folder.parent
    for path in reversed(created):
        path.mkdir()
    return created


class Staging:
    """Outputs written to temporary paths first and renamed onto their targets together."""

    def __init__(self) -> None:
        self._pending: list[tuple[Path, Path]] = []
        self._created: list[Path] = []

    def _temporary(self, target: Path, folder: bool, suffix: str = "") -> Path:
        try:
            self._created += _create_parents(target.parent)
            remove_stale(target.parent)
            prefix = f".{target.name}.demoscrub-{os.getpid()}-"
            if folder:
                return Path(tempfile.mkdtemp(prefix=prefix, suffix=".part", dir=target.parent))
            fd, name = tempfile.mkstemp(
                prefix=prefix, suffix=".part" + suffix, dir=target.parent
            )
            os.close(fd)
            # mkstemp creates 0600; give outputs the permissions an ordinary new file gets.
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(name, 0o666 & ~umask)
            return Path(name)
        except OSError as exc:
            raise DemoscrubError(f"cannot write {target}: {exc.strerror or exc}") from exc

    def file(self, target: str | os.PathLike, suffix: str | None = None) -> Path:
        """A temporary file beside ``target`` that :meth:`commit` renames onto it; it ends in
        ``suffix`` (default: the target's), which writers that go by the suffix need."""
        target = Path(target)
        tmp = self._temporary(target, False, target.suffix if suffix is None else suffix)
        self._pending.append((tmp, target))
        return tmp

    def folder(self, target: str | os.PathLike) -> Path:
        """An empty temporary folder that :meth:`commit` renames onto ``target`` (new or empty)."""
        target = Path(target)
        if target.exists() and (not target.is_dir() or any(target.iterdir())):
            raise DemoscrubError(f"{target}: exists and is not an empty folder")
        tmp = self._temporary(target, folder=True)
        self._pending.append((tmp, target))
        return tmp

    def commit(self) -> None:
        """Rename every temporary path onto its target."""
        for tmp, target in self._pending:
            if tmp.is_dir() and target.is_dir():
                target.rmdir()
            os.replace(tmp, target)
        self._pending.clear()
        self._created.clear()

    def discard(self) -> None:
        """Remove every temporary path not yet committed, and the folders made for them."""
        for tmp, _ in self._pending:
            with contextlib.suppress(OSError):
                if tmp.is_dir():
                    shutil.rmtree(tmp)
                else:
                    tmp.unlink()
        self._pending.clear()
        for folder in self._created:
            with contextlib.suppress(OSError):
                folder.rmdir()
        self._created.clear()


@contextlib.contextmanager
def all_or_nothing() -> Iterator[Staging]:
    """A :class:`Staging` committed if the block succeeds and discarded if it fails (also on
    Ctrl-C and, in the command line, SIGTERM and SIGHUP)."""
    staging = Staging()
    try:
        yield staging
        staging.commit()
    finally:
        staging.discard()


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``target``; rename it onto ``target`` if the block succeeds.

    A failure leaves ``target`` as it was (absent or the old file) and removes the temporary file.
    """
    with all_or_nothing() as staging:
        yield staging.file(target, suffix)


def write_text(target: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``target`` atomically."""
    with atomic_path(target) as tmp:
        tmp.write_text(text)
