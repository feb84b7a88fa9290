"""How far re-fits without random rows move `auto`'s validation loss, in the standard errors its
choice uses: per clean generated set (regime, camera views), re-fits without random rows (one,
1 % and 4 %), random moments (4 %, with views) and random whole episodes (4 %), each against the
re-fit removing nothing, the gain's mean over the validation rows divided by its paired, clustered
standard error. Were that error the whole noise, the gains would spread by 1 and pass 2 about
2 % of the time; what they do is the re-fits' lottery (``select.lottery_variance``). Test data is
not read.

    .venv/bin/python benchmarks/placebo_null.py [--regimes mocap sessions] [--views 1 23]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from demoscrub.detectors.select import (
    AutoOptions,
    criterion_knee,
    lottery_variance,
    refit_proposals,
    split_reference,
    standard_error,
    validation_clusters,
)
from demoscrub.detectors.views import moments
from demoscrub.experiments.generator import generate_benchmark
from demoscrub.policies.fit import derivation_for, fit_policy


def random_removals(train, count: int, rng: np.random.Generator) -> list[tuple[str, np.ndarray]]:
    """(kind, mask) of ``count`` removals of each kind of random unit."""
    n = len(train)
    out = []
    for size, name in ((int(0.04 * n), "rows 4 %"), (int(0.01 * n), "rows 1 %"), (1, "one row")):
        for _ in range(count):
            mask = np.zeros(n, dtype=bool)
            mask[rng.choice(n, max(1, size), replace=False)] = True
            out.append((name, mask))
    units = [("episodes 4 %", train.episodes)]
    codes = moments(train)
    if codes is not None:
        units.insert(0, ("moments 4 %", codes))
    for name, unit in units:
        kinds = np.unique(unit)
        for _ in range(count):
            out.append((name, np.isin(unit, rng.choice(kinds, max(1, int(0.04 * len(kinds))),
                                                        replace=False))))
    return out


def study(regime: str, views: int, count: int, seed: int) -> None:
    bench = generate_benchmark(regime, small=True, seed=seed, errors=("glitch",), views=views)
    train = bench.clean
    policy, _ = fit_policy(train, "nao-imitation", seed=seed, **derivation_for(False))
    options = AutoOptions(race_bound=None)
    anchor, validation = split_reference(bench.reference, options.validation_share, seed)
    knee = criterion_knee(policy, validation, options)
    clusters = validation_clusters(validation)
    removals = random_removals(train, count, np.random.default_rng(seed + 1))
    start = time.perf_counter()
    masks = [np.zeros(len(train), dtype=bool), *(mask for _, mask in removals)]
    losses, _, _ = refit_proposals(policy, train, masks, validation, options, knee=knee)
    seconds = time.perf_counter() - start
    none = losses[0]
    for kind in dict.fromkeys(name for name, _ in removals):
        mine = [loss for (name, _), loss in zip(removals, losses[1:], strict=True)
                if name == kind]
        z = np.array([(none - loss).mean() / standard_error(none - loss, clusters)
                      for loss in mine])
        errors = np.array([standard_error(none - loss, clusters) for loss in mine])
        lottery = lottery_variance(none, mine, clusters)
        print(f"{regime:8s} {views:2d} view(s)  {kind:12s}  gain / error: mean {z.mean():+.2f} "
              f"sd {z.std(ddof=1):.2f} max {z.max():+.2f} beyond 2: {(z > 2).mean():.2f}  "
              f"lottery sd / mean error {np.sqrt(lottery) / errors.mean():.2f}", flush=True)
    print(f"  {len(masks)} re-fits in {seconds:.0f} s", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--regimes", nargs="+", default=["mocap", "sessions"])
    parser.add_argument("--views", nargs="+", type=int, default=[1])
    parser.add_argument("--count", type=int, default=12, help="removals of each kind")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for regime in args.regimes:
        for views in args.views:
            study(regime, views, args.count, args.seed)


if __name__ == "__main__":
    main()
