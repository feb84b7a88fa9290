"""Independent fits side by side: one thread per fit, one torch intra-op thread each.

The detectors' re-fits (cross-validation folds, ``auto``'s proposals) share nothing but their
inputs. Each is a chain of small products, which a second intra-op thread speeds up less than a
second fit running beside it, and torch releases the interpreter lock inside its kernels, so
threads in one process run them in parallel without copying the data into other processes.
Every fit runs with one intra-op thread whatever the number of workers, so the results do not
depend on it.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import torch

T = TypeVar("T")
R = TypeVar("R")

#: The most fits run at once by default: each holds its own activations and gradients. A process
#: that shares the cores with others doing the same (``reproduce``'s workers) sets it to 1.
MAX_WORKERS = 8


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """One torch intra-op thread for the block."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def default_workers(tasks: int) -> int:
    """Fits to run at once: the CPU count, at most :data:`MAX_WORKERS` and ``tasks``."""
    return max(1, min(os.cpu_count() or 1, MAX_WORKERS, tasks))


def fit_all(
    fit: Callable[[T], R],
    items: Sequence[T],
    workers: int | None = None,
    done: Callable[[], None] | None = None,
) -> list[R]:
    """``[fit(item) for item in items]``, ``workers`` at a time (default
    :func:`default_workers`), under one torch intra-op thread; ``done`` is called in the calling
    thread after each fit, in the order of ``items``."""
    workers = default_workers(len(items)) if workers is None else workers
    if workers < 1:
        raise ValueError(f"workers must be positive, got {workers}")
    results = []
    with single_thread():
        if workers == 1:
            for item in items:
                results.append(fit(item))
                if done:
                    done()
            return results
        with ThreadPoolExecutor(workers) as pool:
            for result in pool.map(fit, items):
                results.append(result)
                if done:
                    done()
    return results
