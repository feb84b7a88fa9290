"""How tight the kinematic check's Levenberg-Marquardt fits need to settle.

    .venv/bin/python benchmarks/kinematic_fit.py [--settled 1e-12 1e-10 1e-8] [--repeat 3]

``kinematic.misfit`` fits a camera and body lengths to every row's key joints (three starting
turns, up to 40 iterations each); a fit leaves the batch once a step lowers its cost by at most
``kinematic.SETTLED`` of it. On the 10,000-row key-joint set of ``clean_stages.py`` this script
times ``misfit`` at each ``--settled`` value, interleaved ``--repeat`` times in one process (one
torch thread), and prints for each against the first: the seconds (best of the repeats) and
their ratio, the row-iterations the fits ran, the largest relative difference of the misfits,
and whether the ``kinematic`` candidate's Algorithm 1 removes the same rows at alphas 0.05,
0.10 and 0.20 (scores as ``kinematic.kinematic_scores`` gives them).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from clean_stages import key_joint_sets, load  # the sibling script (benchmarks/ on the path)

from demoscrub.detectors import kinematic
from demoscrub.handling import algorithm1

ALPHAS = (0.05, 0.10, 0.20)


def timed_misfit(states: np.ndarray, actions: np.ndarray, settled: float):
    """(seconds, misfits, row-iterations) of one ``misfit`` with ``SETTLED = settled``."""
    counted = []
    jacobian, kept = kinematic._jacobian_t, kinematic.SETTLED

    def counting(params, limbs):
        counted.append(len(params))
        return jacobian(params, limbs)

    kinematic._jacobian_t, kinematic.SETTLED = counting, settled
    try:
        start = time.perf_counter()
        values = kinematic.misfit(states, actions)
        return time.perf_counter() - start, values, sum(counted)
    finally:
        kinematic._jacobian_t, kinematic.SETTLED = jacobian, kept


def removed(values: np.ndarray) -> list[np.ndarray]:
    scores, _ = kinematic.scores_of_misfit(values**2)
    return [algorithm1(scores, alpha).removed for alpha in ALPHAS]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--settled", nargs="+", type=float, default=[1e-12, 1e-10, 1e-8])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    train, _ = key_joint_sets()
    print(f"{len(train):,} rows, one torch thread, load average {load()}", flush=True)
    seconds = {s: [] for s in args.settled}
    results = {}
    for _ in range(args.repeat):
        for settled in args.settled:
            took, values, work = timed_misfit(train.states, train.actions, settled)
            seconds[settled].append(took)
            results[settled] = (values, work)
    first = args.settled[0]
    base, base_work = results[first]
    base_removed = removed(base)
    best = min(seconds[first])
    for settled in args.settled:
        values, work = results[settled]
        relative = np.abs(values - base) / np.maximum(np.abs(base), np.finfo(float).tiny)
        same = all(np.array_equal(a, b) for a, b in zip(removed(values), base_removed,
                                                         strict=True))
        print(f"SETTLED {settled:.0e}: {min(seconds[settled]):.2f} s (best of {args.repeat}; "
              f"{min(seconds[settled]) / best:.2f}x of {first:.0e}), {work:,} row-iterations "
              f"({work / base_work:.2f}x), largest relative misfit difference "
              f"{relative.max():.1e}, "
              f"kinematic removal at alphas {', '.join(map(str, ALPHAS))} "
              f"{'the same' if same else 'DIFFERENT'}", flush=True)
    print(f"load average {load()}")


if __name__ == "__main__":
    main()
