"""Progress bars for long steps (rich, on stderr), silenced with ``quiet``; bars of worker
processes relayed to the parent's display."""

from __future__ import annotations

import contextlib
import itertools
import os
import sys
import threading
from collections.abc import Iterable, Iterator

from rich.console import Console
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn


class Bar:
    """One task on a rich progress display; ``advance`` and ``update`` are no-ops when quiet."""

    def __init__(self, progress: Progress | None, task: int | None) -> None:
        self._progress, self._task = progress, task

    def advance(self, amount: float = 1.0) -> None:
        if self._progress is not None:
            self._progress.advance(self._task, amount)

    def update(self, **fields) -> None:
        if self._progress is not None:
            self._progress.update(self._task, **fields)


def display() -> Progress:
    """The one kind of progress display demoscrub draws: on stderr, gone when done."""
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TaskProgressColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[info]}"),
    )
    return Progress(*columns, console=Console(file=sys.stderr), transient=True)


@contextlib.contextmanager
def progress_bar(description: str, total: float | None, quiet: bool = False) -> Iterator[Bar]:
    """A progress bar on stderr for one stage of work."""
    if quiet:
        yield Bar(None, None)
        return
    with display() as progress:
        task = progress.add_task(description, total=total, info="")
        yield Bar(progress, task)


def tracked(items: Iterable, description: str, total: int | None = None) -> Iterator:
    """``items`` with a progress bar advancing by one per item."""
    items = list(items) if total is None else items
    with progress_bar(description, len(items) if total is None else total) as bar:
        for item in items:
            yield item
            bar.advance()


# --- bars of worker processes, drawn by the parent ----------------------------------------------

_QUEUE = None
_KEYS = itertools.count()


def start_relaying(queue) -> None:
    """In a worker process: send the progress of :func:`relayed_bar` bars to ``queue``."""
    global _QUEUE
    _QUEUE = queue


class _RelayedBar(Bar):
    """A bar whose updates travel to the parent process."""

    def __init__(self, queue, key) -> None:
        super().__init__(None, None)
        self._queue, self._key = queue, key

    def advance(self, amount: float = 1.0) -> None:
        self._queue.put(("advance", self._key, amount))

    def update(self, **fields) -> None:
        self._queue.put(("update", self._key, fields))


@contextlib.contextmanager
def relayed_bar(description: str, total: int) -> Iterator[Bar]:
    """In a worker process, a bar the parent draws (silent when nothing relays)."""
    if _QUEUE is None:
        yield Bar(None, None)
        return
    key = (os.getpid(), next(_KEYS))
    _QUEUE.put(("open", key, description, total))
    try:
        yield _RelayedBar(_QUEUE, key)
    finally:
        _QUEUE.put(("close", key))


@contextlib.contextmanager
def relay(queue) -> Iterator[None]:
    """In the parent: draw the workers' progress events from ``queue`` until the block ends."""
    if queue is None:
        yield
        return
    progress = display()

    def pump() -> None:
        tasks = {}
        while (event := queue.get()) is not None:
            kind, key = event[0], event[1]
            if kind == "open":
                tasks[key] = progress.add_task(event[2], total=event[3], info="")
            elif kind == "advance":
                progress.advance(tasks[key], event[2])
            elif kind == "update":
                progress.update(tasks[key], **event[2])
            else:
                progress.remove_task(tasks.pop(key))

    thread = threading.Thread(target=pump, daemon=True)
    with progress:
        thread.start()
        try:
            yield
        finally:
            queue.put(None)
            thread.join()
