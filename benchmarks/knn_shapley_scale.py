"""`knn-shapley` at scale: seconds and peak memory of `knn_shapley_values` on generated
key-joint-sized data (12 states, 8 actions), up to N = 100,000 training and M = 3,000 reference
demonstrations, and a check that the scores are the exact closed form computed other ways.

Checks, before the timings: on N = 8 the scores equal the brute-force Shapley values over all
coalitions (the function of tests/test_knn_shapley.py) to 1e-10; on N = 3,000 with exact copies
they equal the recursion term by term (`shapley_of_sorted`, one unbatched [M, N, d] call) with
the neighbours ordered another way (column-by-column squared differences, `np.lexsort`).

Peak memory is what tracemalloc saw numpy allocate during the call (the inputs excluded), beside
the 8 N M bytes that one N x M float64 array would take; CPU seconds are the process's, over all
threads (on a shared machine less sensitive to the load than the wall-clock seconds).

Both paths to the values are timed side by side at every size, on the same data: numba's two loops
per reference demonstration (`compiled`, the `fast` extra; compiled once before the timings, the
compile's seconds printed) and the vectorised numpy recursion, with the ratio of their seconds.

    .venv/bin/python benchmarks/knn_shapley_scale.py [--sizes 10000x300 100000x3000] [--workers 1]
        [--paths compiled vectorised]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

from demoscrub.valuation import knn_passes, knn_shapley_values
from demoscrub.valuation.knn_shapley import shapley_of_sorted, state_scale

SIZES = ("10000x300", "30000x1000", "100000x300", "100000x3000")
PATHS = {"compiled": True, "vectorised": False}
N_STATES, N_ACTIONS, K = 12, 8, 5


def load() -> str:
    return f"load {os.getloadavg()[0]:.2f}"


def generated(n: int, m: int, seed: int, copies: bool = False):
    """Training and reference sets: states ~ N(0, 1) in 12 columns of different units, actions a
    smooth function of the states plus noise, 5 % of the training actions grossly wrong."""
    rng = np.random.default_rng(seed)
    units = rng.uniform(0.1, 100.0, size=N_STATES)
    mixing = rng.normal(size=(N_STATES, N_ACTIONS)) / np.sqrt(N_STATES)

    def draw(rows: int, noise: float):
        states = rng.normal(size=(rows, N_STATES))
        actions = np.tanh(states @ mixing) + noise * rng.normal(size=(rows, N_ACTIONS))
        return states * units, actions

    train_states, train_actions = draw(n, 0.1)
    bad = rng.choice(n, size=n // 20, replace=False)
    train_actions[bad] += rng.normal(scale=1.5, size=(len(bad), N_ACTIONS))
    if copies:  # a tenth of the states repeat another row's, with its own action
        rows = rng.choice(n, size=n // 10, replace=False)
        train_states[rows] = train_states[rng.integers(0, n, size=len(rows))]
    reference_states, reference_actions = draw(m, 0.02)
    return train_states, train_actions, reference_states, reference_actions


def other_way(train_states, train_actions, reference_states, reference_actions, k):
    """The values from the term-by-term recursion on all M sorted residual rows at once, the
    neighbours ordered by column-by-column squared differences and np.lexsort (ties by row)."""
    scale = state_scale(train_states)
    train_z, reference_z = train_states / scale, reference_states / scale
    squared = np.zeros((len(reference_z), len(train_z)))
    for column in range(train_z.shape[1]):
        squared += (reference_z[:, column, None] - train_z[None, :, column]) ** 2
    rows = np.arange(len(train_z))
    order = np.stack([np.lexsort((rows, row)) for row in squared])
    constant = train_actions.mean(axis=0)
    empty = -((constant - reference_actions) ** 2).mean(axis=1)
    values = shapley_of_sorted(train_actions[order] - reference_actions[:, None, :], k, empty)
    total = np.zeros(len(train_z))
    np.add.at(total, order.ravel(), values.ravel())
    return total / len(reference_z)


def checks(paths: list[str]) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from test_knn_shapley import brute_force_shapley  # noqa: PLC0415  (the tests' oracle)

    for path in paths:
        compiled = PATHS[path]
        worst = 0.0
        for k in (1, 3, 8):
            sets = generated(8, 4, seed=k)
            exact = brute_force_shapley(*sets, k)
            closed = knn_shapley_values(*sets, k=k, compiled=compiled)
            worst = max(worst, np.abs(closed - exact).max())
        print(f"{path}: N = 8, M = 4, k 1/3/8: max |closed form - brute force| = {worst:.1e}")
        assert worst < 1e-10
        sets = generated(3000, 40, seed=1, copies=True)
        for k in (1, K, 50):
            fast = knn_shapley_values(*sets, k=k, batch_size=7, compiled=compiled)
            slow = other_way(*sets, k)
            gap = np.abs(fast - slow).max() / np.abs(slow).max()
            print(
                f"{path}: N = 3000 (300 copied states), M = 40, k = {k}: max |difference| / "
                f"max |value| = {gap:.1e}"
            )
            assert gap < 1e-10


def measure(sets, workers: int | None, compiled: bool) -> dict:
    n = len(sets[0])
    tracemalloc.start()
    start, cpu = time.perf_counter(), time.process_time()
    values = knn_shapley_values(*sets, k=K, workers=workers, compiled=compiled)
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert values.shape == (n,) and np.isfinite(values).all()
    return {"seconds": seconds, "cpu": cpu, "peak": peak, "load": os.getloadavg()[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=list(SIZES), help="N x M, e.g. 10000x300")
    parser.add_argument("--workers", type=int, help="threads (default: the library's)")
    parser.add_argument("--no-checks", action="store_true")
    parser.add_argument("--paths", nargs="+", choices=list(PATHS), default=list(PATHS))
    args = parser.parse_args()
    print(f"{os.cpu_count()} CPUs, k = {K}, workers {args.workers or 'default'}; {load()}")
    if "compiled" in args.paths:
        if knn_passes.compiled() is None:
            sys.exit("the compiled path needs numba: pip install 'demoscrub[fast]'")
        start = time.perf_counter()
        knn_shapley_values(*generated(20, 2, seed=0), k=K, compiled=True)
        print(f"numba compile (or load from its cache): {time.perf_counter() - start:.1f} s")
    if not args.no_checks:
        checks(args.paths)
    print(
        "| N | M | path | seconds | CPU seconds | ns per pair | peak MB | N x M float64, MB | "
        "load | seconds / compiled's |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for size in args.sizes:
        n, m = (int(part) for part in size.lower().split("x"))
        sets = generated(n, m, seed=0)
        first = None
        for path in args.paths:
            got = measure(sets, args.workers, PATHS[path])
            first = first or got["seconds"]
            print(
                f"| {n:,} | {m:,} | {path} | {got['seconds']:.1f} | {got['cpu']:.1f} | "
                f"{got['seconds'] / (n * m) * 1e9:.0f} | "
                f"{got['peak'] / 1e6:.0f} | {8 * n * m / 1e6:,.0f} | {got['load']:.2f} | "
                f"{got['seconds'] / first:.2f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
