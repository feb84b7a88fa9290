"""Can a proposal's re-fit stop at the race's pause once it cannot beat removing nothing?

`auto` pauses every proposal's re-fit after ``select.RACE_ITER`` L-BFGS iterations and stops
those far behind the best one. A first round then takes only a removal that beats removing
nothing by ``select.GAIN_BOUND`` standard errors (a later round by the Bonferroni bound). A
re-fit whose gain over removing nothing is well below that bound at the pause would be
stopped too if its gain could not grow past the bound by the end. This script measures how far
it grows: per small set of each ``--regimes`` (every error kind at 8 and 32 %, seed 0, clean
seeds 0-2, theta_hat as `clean` derives it), every proposal of `auto`'s first round is re-fitted
to the pause and then to the end (the same iterations as one uninterrupted re-fit), removing
nothing too, and judged by `auto`'s criterion on the validation part of the reference set.

Printed: per set the proposals, the largest growth of the gain (end minus pause, in standard
errors), and for every ``--margins`` m how many re-fits a rule stopping those with a gain at the
pause below bound - m would stop, how many of them would have ended beyond the bound, and
whether the first round's choice (``select.choose_gated``) is the same as with every re-fit
run to the end.

    .venv/bin/python benchmarks/gain_race.py [--regimes sessions mocap] [--margins 1 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from demoscrub.detectors.residual import demonstration_losses
from demoscrub.detectors.select import (
    GAIN_BOUND,
    RACE_BOUND,
    RACE_ITER,
    AutoOptions,
    behind,
    candidate_scores,
    choose_gated,
    criterion_knee,
    criterion_losses,
    propose,
    split_reference,
    standard_error,
    validation_clusters,
)
from demoscrub.experiments.generator import ERROR_KINDS, generate_benchmark
from demoscrub.policies.fit import StagedRefit, derivation_for, fit_policy, policy_l2


def gain_se(losses: np.ndarray, baseline: np.ndarray, clusters) -> float:
    """The gain of ``losses`` over ``baseline`` in standard errors (paired, clustered)."""
    gain = baseline - losses
    error = standard_error(gain, clusters)
    return float(gain.mean() / error) if error > 0 else 0.0


def study(regime: str, errors: tuple[str, ...], share: float, seed: int, options: AutoOptions):
    """(pause gains, end gains, behind-the-best at the pause, removed counts, chosen key, keys)
    of every proposal of one set's first round."""
    bench = generate_benchmark(regime, small=True, seed=seed, errors=errors)
    train = bench.clean if share == 0 else bench.corrupted[share]
    policy, _ = fit_policy(train, "nao-imitation", seed=seed, **derivation_for(False))
    anchor, validation = split_reference(bench.reference, options.validation_share, seed)
    scores = candidate_scores(policy, train, anchor, options, seed, True, validation=validation)
    _, masks = propose(dict(scores), options.alphas, None, len(train))
    knee = criterion_knee(policy, validation, options)
    l2 = policy_l2(policy)

    def losses(fit):
        return criterion_losses(demonstration_losses(fit.model(), validation.states,
                                                     validation.actions, options.batch_size), knee)

    paused, ended = [], []
    for mask in masks.values():
        fit = StagedRefit(policy.module, train.states[~mask], train.actions[~mask], l2=l2)
        fit.advance(RACE_ITER)
        paused.append(losses(fit))
        fit.advance(options.refit_max_iter - RACE_ITER)
        ended.append(losses(fit))
    clusters = validation_clusters(validation)
    best = paused[min(range(len(paused)), key=lambda i: paused[i].mean())]
    keys = list(masks)
    removed = {key: int(mask.sum()) for key, mask in masks.items()}
    return (np.array([gain_se(p, paused[0], clusters) for p in paused]),
            np.array([gain_se(e, ended[0], clusters) for e in ended]),
            np.array([behind(p, best, clusters) for p in paused]),
            dict(zip(keys, ended, strict=True)), removed, clusters, keys)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--regimes", nargs="+", default=["sessions", "mocap"])
    parser.add_argument("--kinds", nargs="+", default=list(ERROR_KINDS), choices=ERROR_KINDS)
    parser.add_argument("--shares", nargs="+", type=float, default=[0.08, 0.32])
    parser.add_argument("--clean-seeds", nargs="*", type=int, default=[0, 1, 2])
    parser.add_argument("--margins", nargs="+", type=float, default=[0.5, 1.0, 1.5, 2.0])
    args = parser.parse_args()
    options = AutoOptions()
    sets = [(regime, ("glitch",), 0.0, seed) for regime in args.regimes
            for seed in args.clean_seeds]
    sets += [(regime, (kind,), share, 0) for regime in args.regimes for kind in args.kinds
             for share in args.shares]
    total = {m: [0, 0, 0, 0] for m in args.margins}  # stopped, would have earned, changed, all
    growth = []
    start = time.perf_counter()
    for regime, errors, share, seed in sets:
        pause, end, lag, ended, removed, clusters, keys = study(regime, errors, share, seed,
                                                                options)
        raced = lag > RACE_BOUND  # what auto's race stops now
        raced[0] = False
        growth.append(float((end - pause)[1:].max()) if len(keys) > 1 else 0.0)
        chosen = choose_gated({k: ended[k] for k, r in zip(keys, raced, strict=True) if not r},
                              removed, clusters, bound=GAIN_BOUND)
        line = [f"{regime} {'+'.join(errors) if share else 'clean'} {share:g} seed {seed}: "
                f"{len(keys)} re-fits, {int(raced.sum())} raced, growth max {growth[-1]:+.2f}"]
        for m in args.margins:
            stop = raced | (pause < GAIN_BOUND - m)
            stop[0] = False
            lost = int((stop & ~raced & (end > GAIN_BOUND)).sum())
            kept = {k: ended[k] for k, s in zip(keys, stop, strict=True) if not s}
            same = choose_gated(kept, removed, clusters, bound=GAIN_BOUND,
                                baseline_losses=ended[keys[0]]) == chosen
            total[m][0] += int((stop & ~raced).sum())
            total[m][1] += lost
            total[m][2] += int(not same)
            total[m][3] += len(keys) - 1
            line.append(f"m {m:g}: stops {int((stop & ~raced).sum())} more, {lost} would earn, "
                        f"{'same' if same else 'CHANGED'}")
        print("; ".join(line), flush=True)
    print(f"\n{len(sets)} sets, {time.perf_counter() - start:.0f} s; the gain's growth from the "
          f"pause to the end: max {max(growth):+.2f}, median of the sets' max "
          f"{np.median(growth):+.2f} standard errors")
    for m, (stopped, lost, changed, refits) in total.items():
        print(f"margin {m:g}: stops {stopped} of {refits} re-fits more at the pause "
              f"({stopped / max(refits, 1):.0%}), {lost} of them would have beaten the bound, "
              f"{changed} choices changed")


if __name__ == "__main__":
    main()
