"""`auto` with its proposals' re-fits raced (those far behind the best stop at the pause of
their L-BFGS) against every re-fit run to the end, side by side on the same theta_hat.

    .venv/bin/python benchmarks/race.py [--sets big small] [--regimes sessions mocap]
        [--repeat 2] [--bounds 4 3]

``big``: ``clean_stages.py``'s 10,000 key-joint demonstrations and its reference set, theta_hat
derived as ``clean`` derives it for ``auto``; the runs alternate ``--repeat`` times. ``small``:
the benchmark's small sets of each ``--regimes``, clean seeds 0-2 and every error kind at 8 and
32 % (seed 0), one run each. Printed per set: seconds, re-fits and those stopped early, the
chosen detector, alpha and rows, and whether the removal is the same row for row; then the
ratio of the summed seconds. The load average is printed: only ratios within one run count.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

import numpy as np
from clean_stages import POLICY, key_joint_sets

from demoscrub.detectors.select import AutoOptions, auto, removal
from demoscrub.experiments.generator import ERROR_KINDS, generate_benchmark
from demoscrub.policies.fit import derivation_for, fit_policy


def load() -> str:
    return "/".join(f"{v:.1f}" for v in os.getloadavg())


def run(policy, train, reference, options) -> tuple[float, dict, np.ndarray]:
    start = time.perf_counter()
    scores = auto(policy, train, reference, options, seed=0)
    d = scores.diagnostics
    return time.perf_counter() - start, d, removal(scores.score, d["alpha"], None)


def compare(name, policy, train, reference, bounds, repeat, totals) -> None:
    """Every bound (None: no race) on one set, alternated ``repeat`` times; the best time."""
    best, outcome = {}, {}
    for _ in range(repeat):
        for bound in bounds:
            seconds, d, removed = run(policy, train, reference,
                                      replace(AutoOptions(), race_bound=bound))
            best[bound] = min(best.get(bound, np.inf), seconds)
            outcome[bound] = (d, removed)
    reference_removed = outcome[None][1]
    for bound in bounds:
        d, removed = outcome[bound]
        totals[bound] = totals.get(bound, 0.0) + best[bound]
        same = "yes" if np.array_equal(removed, reference_removed) else "NO"
        print(f"| {name} | {bound if bound is not None else 'none'} | {best[bound]:.2f} | "
              f"{d['refits']} | {d['refits_stopped_early']} | {d['chosen']} at "
              f"{d['alpha']:g}, {int(removed.sum())} rows | {same} | {load()} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", nargs="+", default=["big", "small"], choices=["big", "small"])
    parser.add_argument("--regimes", nargs="+", default=["sessions", "mocap"])
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--bounds", nargs="+", type=float, default=[4.0])
    args = parser.parse_args()
    bounds = [None, *args.bounds]
    print(f"load average {load()}")
    print("| set | race bound | auto seconds | re-fits | stopped early | chosen | same removal "
          "| load |\n|---|---|---|---|---|---|---|---|")
    totals: dict = {}
    if "big" in args.sets:
        train, reference = key_joint_sets()
        policy, _ = fit_policy(train, POLICY, seed=0, **derivation_for(False))
        compare("10,000 key joints", policy, train, reference, bounds, args.repeat, totals)
    if "small" in args.sets:
        for regime in args.regimes:
            sets = [(None, 0.0, seed) for seed in range(3)]
            sets += [(kind, share, 0) for kind in ERROR_KINDS for share in (0.08, 0.32)]
            for kind, share, seed in sets:
                bench = generate_benchmark(regime, small=True, seed=seed,
                                           errors=(kind or "glitch",))
                train = bench.corrupted[share] if share else bench.clean
                policy, _ = fit_policy(train, POLICY, seed=seed, **derivation_for(False))
                label = f"{regime} {kind or 'clean'} {share:.0%} seed {seed}"
                compare(label, policy, train, bench.reference, bounds, 1, totals)
    for bound in bounds[1:]:
        print(f"\nsummed seconds, race bound {bound:g} against none: {totals[bound]:.1f} / "
              f"{totals[None]:.1f} = {totals[bound] / totals[None]:.2f}x")


if __name__ == "__main__":
    main()
