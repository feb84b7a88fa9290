"""The reproduction report: run the paper's experiments on the generated benchmark for each
regime, then write the pages (:mod:`demoscrub.report.pages`) and figures
(:mod:`demoscrub.report.figures`).

The regimes are independent, so with two or more CPU cores each runs in its own process with one
torch thread. The networks are small: on them a second intra-op thread costs more in
synchronisation than it saves (several times slower when other work shares the cores), while a
second process doubles the throughput. The workers' progress is relayed to bars in this process.
"""

from __future__ import annotations

import contextlib
import importlib.util
import itertools
import os
import threading
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import pandas as pd
import torch
from rich.console import Console
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn

from demoscrub.detectors.registry import DEFAULT_DETECTOR, DETECTORS
from demoscrub.errors import DemoscrubError
from demoscrub.experiments.generator import REGIMES, generate_benchmark
from demoscrub.experiments.paper import FULL, QUICK, Settings, run_regime
from demoscrub.policies.models import POLICIES
from demoscrub.policies.nao_imitation import NaoImitationPolicy
from demoscrub.progress import Bar, progress_bar
from demoscrub.report.pages import headline_json, headline_text, render_figures, write_report

__all__ = ["headline_json", "headline_text", "reproduce", "run_regimes", "write_report"]


def reproduce(
    out_dir: str | Path,
    *,
    regimes: Sequence[str] = REGIMES,
    quick: bool = False,
    seed: int = 0,
    policy: str = NaoImitationPolicy.name,
    detector: str = DEFAULT_DETECTOR,
    quiet: bool = False,
    command: str = "demoscrub reproduce",
) -> dict[str, dict]:
    """Run every experiment for ``regimes`` and write the report into ``out_dir``.

    ``quick`` uses the small benchmark (720 / 240 / 240 demonstrations) and smaller training
    budgets. Returns the results per regime (what :func:`headline_text` summarises).
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise DemoscrubError(f"--out {out_dir}: exists and is not a folder")
    for regime in regimes:
        if regime not in REGIMES:
            raise DemoscrubError(f"unknown regime {regime!r}; expected one of "
                                 f"{', '.join(REGIMES)}")
    if policy not in POLICIES:
        raise DemoscrubError(f"unknown policy {policy!r}; expected one of {', '.join(POLICIES)}")
    if detector not in DETECTORS:
        raise DemoscrubError(f"unknown detector {detector!r}; expected one of "
                             f"{', '.join(DETECTORS)}")
    settings = QUICK if quick else FULL
    study = detector_study_available()
    start = time.perf_counter()
    runs = run_regimes(regimes, settings=settings, seed=seed, policy=policy, detector=detector,
                       detector_study=study and not quick, quiet=quiet)
    meta = {
        "command": command,
        "seconds": time.perf_counter() - start,
        "quick": quick,
        "regimes": list(regimes),
        "detector_study": "unavailable" if not study else "skipped" if quick else "ran",
    }
    with progress_bar("writing the report", total=1, quiet=quiet) as bar:
        write_report(out_dir, runs.results, meta, runs.images, runs.detector_table)
        bar.advance()
    return runs.results


def detector_study_available() -> bool:
    """Whether issue 4's detection study (:mod:`demoscrub.experiments.detection`) is installed."""
    return importlib.util.find_spec("demoscrub.experiments.detection") is not None


@dataclass
class Runs:
    """What the experiments produced: results and figures per regime, and the detector study's
    table (None when it was not run)."""

    results: dict[str, dict]
    images: dict[str, bytes]
    detector_table: pd.DataFrame | None


def run_regimes(
    regimes: Sequence[str],
    *,
    settings: Settings,
    seed: int,
    policy: str,
    detector: str,
    detector_study: bool = False,
    quiet: bool = False,
    workers: int | None = None,
) -> Runs:
    """:func:`~demoscrub.experiments.paper.run_regime` and the figures for each regime, and
    with ``detector_study`` the detectors table of each regime, in parallel processes when there
    are cores for them."""
    jobs = [("regime", regime) for regime in regimes]
    if detector_study:
        jobs += [("detectors", regime) for regime in regimes]
    if workers is None:
        workers = min(len(regimes), os.cpu_count() or 1)
    if workers <= 1:
        with single_thread():
            done = [_job(job, settings, seed, policy, detector, _local_progress(quiet))
                    for job in jobs]
    else:
        context = get_context("spawn")
        queue = None if quiet else context.Queue()
        with (
            _relay(queue),
            ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                initializer=_start_worker, initargs=(queue,)) as pool,
        ):
            futures = [pool.submit(_worker, job, settings, seed, policy, detector)
                       for job in jobs]
            done = [future.result() for future in futures]
    outputs = dict(zip(jobs, done, strict=True))
    tables = [outputs[("detectors", r)] for r in regimes if ("detectors", r) in outputs]
    return Runs(
        results={r: outputs[("regime", r)][0] for r in regimes},
        images={name: png for r in regimes for name, png in outputs[("regime", r)][1].items()},
        detector_table=pd.concat(tables, ignore_index=True) if tables else None,
    )


def _job(job, settings, seed, policy, detector, progress):
    kind, regime = job
    if kind == "regime":
        return _run(regime, settings, seed, policy, detector, progress)
    return _detector_rows(regime, seed, policy, progress)


def _detector_rows(regime: str, seed: int, policy: str, progress) -> pd.DataFrame:
    """Issue 4's detectors x corruption levels table for one regime, on the small sets: its
    trainings are full derivations, which the full-size sets would make a matter of many
    minutes."""
    from demoscrub.experiments.detection import detector_table

    with progress(f"{regime}: detector study (small sets)", 1) as bar:
        table = detector_table(regimes=(regime,), small=True, seed=seed, policy=policy)
        bar.advance()
    return table


def _run(regime, settings, seed, policy, detector, progress) -> tuple[dict, dict[str, bytes]]:
    bench = generate_benchmark(regime, small=settings.small, seed=seed)
    result = run_regime(bench, policy=policy, detector=detector, settings=settings, seed=seed,
                        progress=progress)
    with progress(f"{regime}: drawing figures", 1) as bar:
        images = render_figures(result)
        bar.advance()
    return result, images


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """One torch intra-op thread for the block (see the module docstring)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _local_progress(quiet: bool):
    def factory(description: str, total: int):
        return progress_bar(description, total, quiet=quiet)

    return factory


# --- worker processes and their progress --------------------------------------------------------

_QUEUE = None
_KEYS = itertools.count()


def _start_worker(queue) -> None:
    global _QUEUE
    _QUEUE = queue
    torch.set_num_threads(1)


def _worker(job, settings, seed, policy, detector):
    return _job(job, settings, seed, policy, detector, _relayed_progress)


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
def _relayed_progress(description: str, total: int) -> Iterator[Bar]:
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
def _relay(queue) -> Iterator[None]:
    """Draw the workers' progress events on stderr until the block ends."""
    if queue is None:
        yield
        return
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), TaskProgressColumn(),
               TimeElapsedColumn(), TextColumn("{task.fields[info]}"))
    progress = Progress(*columns, console=Console(stderr=True), transient=True)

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
