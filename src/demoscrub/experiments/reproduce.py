"""Running the paper's experiments on the generated benchmark for each regime, and the studies
that go with them (detectors, error kinds).

The regimes and studies are independent, so with two or more CPU cores each runs in its own
process with one torch thread. The networks are small: on them a second intra-op thread costs
more in synchronisation than it saves (several times slower when other work shares the cores),
while a second process doubles the throughput. The workers' progress is relayed to bars in this
process.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context

import pandas as pd
import torch

from demoscrub import fits
from demoscrub.errors import DemoscrubError
from demoscrub.experiments.generator import ERROR_KINDS, check_errors, generate_benchmark
from demoscrub.experiments.paper import run_regime
from demoscrub.experiments.results import RegimeResult, Settings
from demoscrub.fits import single_thread
from demoscrub.progress import progress_bar, relay, relayed_bar, start_relaying

#: Draws the figures of one regime's results: name -> PNG bytes.
Render = Callable[[RegimeResult], dict[str, bytes]]


@dataclass
class Runs:
    """What the experiments produced: results and figures per regime, and the tables of the
    detector and error-kind studies (None when not run)."""

    results: dict[str, RegimeResult]
    images: dict[str, bytes]
    detector_table: pd.DataFrame | None
    error_kind_table: pd.DataFrame | None


@dataclass(frozen=True)
class _Plan:
    """What every job of one :func:`run_regimes` call shares (sent to the workers once per job)."""

    settings: Settings
    seed: int
    policy: str
    detector: str
    render: Render | None
    error_kinds: tuple[str, ...]
    compared: tuple[tuple[str, tuple[str, ...]], ...]


def regime_error_kinds(kinds: Sequence[str], regime: str) -> tuple[str, ...]:
    """The error kinds of ``kinds`` that ``regime`` can have (``lag`` needs episodes of
    consecutive frames): those :func:`~demoscrub.experiments.generator.check_errors` accepts."""
    accepted = []
    for kind in kinds:
        try:
            check_errors((kind,), regime)
        except DemoscrubError:
            continue
        accepted.append(kind)
    return tuple(accepted)


def check_error_kinds(kinds: Sequence[str], regimes: Sequence[str]) -> tuple[str, ...]:
    """The error kinds of the error-kind study, each once, in the order of
    :data:`~demoscrub.experiments.generator.ERROR_KINDS`.

    Raises a :class:`DemoscrubError` for an unknown kind, for none, and for a kind that none of
    ``regimes`` can have (``lag`` with only ``iid``); a regime leaves out the kinds it cannot have.
    """
    kinds = tuple(kinds)
    refused = [kind for kind in kinds if not any(regime_error_kinds((kind,), r) for r in regimes)]
    if refused or not kinds:
        # check_errors refuses these in every regime: its message says why.
        check_errors(refused[:1], regimes[0])
    return tuple(kind for kind in ERROR_KINDS if kind in kinds)


def run_regimes(
    regimes: Sequence[str],
    *,
    settings: Settings,
    seed: int,
    policy: str,
    detector: str,
    render: Render | None = None,
    detector_study: bool = False,
    error_kinds: Sequence[str] = (),
    compared: Mapping[str, Sequence[str]] | None = None,
    quiet: bool = False,
    workers: int | None = None,
) -> Runs:
    """:func:`~demoscrub.experiments.paper.run_regime` for each regime, its figures drawn by
    ``render`` (results -> PNG bytes by name) in the same process, with ``detector_study`` the
    detectors table of each regime, and with ``error_kinds`` (refused by
    :func:`check_error_kinds` when the study cannot run them) the error-kind table of each
    regime, with ``compared`` other policies and their detectors in it; in parallel processes
    when there are cores for them."""
    error_kinds = check_error_kinds(error_kinds, regimes) if error_kinds else ()
    others = tuple((name, tuple(names)) for name, names in (compared or {}).items())
    plan = _Plan(settings, seed, policy, detector, render, error_kinds, others)
    jobs = [("regime", regime) for regime in regimes]
    if detector_study:
        jobs += [("detectors", regime) for regime in regimes]
    jobs += [("errors", regime) for regime in regimes if regime_error_kinds(error_kinds, regime)]
    if workers is None:
        workers = min(len(jobs), os.cpu_count() or 1)
    if workers <= 1:
        with single_thread():
            done = [_job(job, plan, _local_progress(quiet)) for job in jobs]
    else:
        context = get_context("spawn")
        queue = None if quiet else context.Queue()
        with (
            relay(queue),
            ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                initializer=_start_worker, initargs=(queue,)) as pool,
        ):
            futures = [pool.submit(_worker, job, plan) for job in jobs]
            done = [future.result() for future in futures]
    outputs = dict(zip(jobs, done, strict=True))

    def table(study: str) -> pd.DataFrame | None:
        tables = [outputs[(study, r)] for r in regimes if (study, r) in outputs]
        return pd.concat(tables, ignore_index=True) if tables else None

    return Runs(
        results={r: outputs[("regime", r)][0] for r in regimes},
        images={name: png for r in regimes for name, png in outputs[("regime", r)][1].items()},
        detector_table=table("detectors"),
        error_kind_table=table("errors"),
    )


def _job(job, plan: _Plan, progress):
    kind, regime = job
    if kind == "regime":
        return _run(regime, plan, progress)
    if kind == "detectors":
        return _detector_rows(regime, plan.seed, plan.policy, progress)
    return _error_kind_rows(regime, plan, progress)


def _detector_rows(regime: str, seed: int, policy: str, progress) -> pd.DataFrame:
    """The detectors x corruption levels table for one regime, on the small sets: its
    trainings are full derivations, which the full-size sets would make a matter of many
    minutes."""
    from demoscrub.experiments.detection import detector_table

    with progress(f"{regime}: detector study (small sets)", 1) as bar:
        table = detector_table(regimes=(regime,), small=True, seed=seed, policy=policy)
        bar.advance()
    return table


def _error_kind_rows(regime: str, plan: _Plan, progress) -> pd.DataFrame:
    """The error-kind table for one regime (each kind alone, and all mixed), on the small sets
    for the reason of :func:`_detector_rows`."""
    from demoscrub.experiments.error_kinds import error_kind_table

    with progress(f"{regime}: error-kind study (small sets)", 1) as bar:
        table = error_kind_table(regimes=(regime,),
                                 kinds=regime_error_kinds(plan.error_kinds, regime), small=True,
                                 seed=plan.seed, policy=plan.policy,
                                 compared=dict(plan.compared))
        bar.advance()
    return table


def _run(regime, plan: _Plan, progress):
    bench = generate_benchmark(regime, small=plan.settings.small, seed=plan.seed)
    result = run_regime(bench, policy=plan.policy, detector=plan.detector,
                        settings=plan.settings, seed=plan.seed, progress=progress)
    images = {}
    if plan.render is not None:
        with progress(f"{regime}: drawing figures", 1) as bar:
            images = plan.render(result)
            bar.advance()
    return result, images


def _local_progress(quiet: bool):
    def factory(description: str, total: int):
        return progress_bar(description, total, quiet=quiet)

    return factory


# --- worker processes -----------------------------------------------------------------------


def _start_worker(queue) -> None:
    start_relaying(queue)
    torch.set_num_threads(1)
    # The processes already fill the cores: each fits its detectors' re-fits one at a time.
    fits.MAX_WORKERS = 1


def _worker(job, plan: _Plan):
    return _job(job, plan, relayed_bar)
