"""Running the paper's experiments on the generated benchmark for each regime.

The regimes are independent, so with two or more CPU cores each runs in its own process with one
torch thread. The networks are small: on them a second intra-op thread costs more in
synchronisation than it saves (several times slower when other work shares the cores), while a
second process doubles the throughput. The workers' progress is relayed to bars in this process.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context

import pandas as pd
import torch

from demoscrub.experiments.generator import generate_benchmark
from demoscrub.experiments.paper import run_regime
from demoscrub.experiments.results import RegimeResult, Settings
from demoscrub.progress import progress_bar, relay, relayed_bar, start_relaying

#: Draws the figures of one regime's results: name -> PNG bytes.
Render = Callable[[RegimeResult], dict[str, bytes]]


@dataclass
class Runs:
    """What the experiments produced: results and figures per regime, and the detector study's
    table (None when it was not run)."""

    results: dict[str, RegimeResult]
    images: dict[str, bytes]
    detector_table: pd.DataFrame | None


def run_regimes(
    regimes: Sequence[str],
    *,
    settings: Settings,
    seed: int,
    policy: str,
    detector: str,
    render: Render | None = None,
    detector_study: bool = False,
    quiet: bool = False,
    workers: int | None = None,
) -> Runs:
    """:func:`~demoscrub.experiments.paper.run_regime` for each regime, its figures drawn by
    ``render`` (results -> PNG bytes by name) in the same process, and with ``detector_study``
    the detectors table of each regime, in parallel processes when there are cores for them."""
    jobs = [("regime", regime) for regime in regimes]
    if detector_study:
        jobs += [("detectors", regime) for regime in regimes]
    if workers is None:
        workers = min(len(regimes), os.cpu_count() or 1)
    if workers <= 1:
        with single_thread():
            done = [_job(job, settings, seed, policy, detector, render, _local_progress(quiet))
                    for job in jobs]
    else:
        context = get_context("spawn")
        queue = None if quiet else context.Queue()
        with (
            relay(queue),
            ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                initializer=_start_worker, initargs=(queue,)) as pool,
        ):
            futures = [pool.submit(_worker, job, settings, seed, policy, detector, render)
                       for job in jobs]
            done = [future.result() for future in futures]
    outputs = dict(zip(jobs, done, strict=True))
    tables = [outputs[("detectors", r)] for r in regimes if ("detectors", r) in outputs]
    return Runs(
        results={r: outputs[("regime", r)][0] for r in regimes},
        images={name: png for r in regimes for name, png in outputs[("regime", r)][1].items()},
        detector_table=pd.concat(tables, ignore_index=True) if tables else None,
    )


def _job(job, settings, seed, policy, detector, render, progress):
    kind, regime = job
    if kind == "regime":
        return _run(regime, settings, seed, policy, detector, render, progress)
    return _detector_rows(regime, seed, policy, progress)


def _detector_rows(regime: str, seed: int, policy: str, progress) -> pd.DataFrame:
    """The detectors x corruption levels table for one regime, on the small sets: its
    trainings are full derivations, which the full-size sets would make a matter of many
    minutes."""
    from demoscrub.experiments.detection import detector_table

    with progress(f"{regime}: detector study (small sets)", 1) as bar:
        table = detector_table(regimes=(regime,), small=True, seed=seed, policy=policy)
        bar.advance()
    return table


def _run(regime, settings, seed, policy, detector, render, progress):
    bench = generate_benchmark(regime, small=settings.small, seed=seed)
    result = run_regime(bench, policy=policy, detector=detector, settings=settings, seed=seed,
                        progress=progress)
    images = {}
    if render is not None:
        with progress(f"{regime}: drawing figures", 1) as bar:
            images = render(result)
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


# --- worker processes -----------------------------------------------------------------------


def _start_worker(queue) -> None:
    start_relaying(queue)
    torch.set_num_threads(1)


def _worker(job, settings, seed, policy, detector, render):
    return _job(job, settings, seed, policy, detector, render, relayed_bar)
