"""Fidelity of the influence approximation: predicted vs actual leave-one-out change of the
reference loss, per policy, curvature and solver (the measurement behind the defaults).

    python benchmarks/fidelity.py [--n-train 120] [--retrain 30]

For each configuration: 30 demonstrations (the 10 most negative, the 10 most positive, 10 at
random) are removed one at a time and the policy is retrained from theta_hat to a tight minimum;
the table gives the Pearson and Spearman correlation of the predicted with the actual change.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.stats import spearmanr

from demoscrub.experiments.leave_one_out import leave_one_out_changes
from demoscrub.experiments.synthetic import synthetic_sets
from demoscrub.pipeline import compute_influence, fit_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-train", type=int, default=120)
    parser.add_argument("--retrain", type=int, default=30)
    parser.add_argument("--l2", type=float, default=1e-2)
    args = parser.parse_args()
    train, ref, _ = synthetic_sets(n_train=args.n_train, n_ref=args.n_train // 2, d=6, k=2, seed=3)
    print(f"N = {len(train)}, M = {len(ref)}, l2 = {args.l2}, {args.retrain} retrainings each")
    print(f"{'policy':8} {'curvature':13} {'solver':7} {'Pearson':>8} "
          f"{'Spearman':>9} {'seconds':>8}")
    for name, config in (("linear", {}), ("mlp", {"hidden": (16,)}), ("convnet", {})):
        l2 = 0.0 if name == "linear" else args.l2
        policy, _ = fit_policy(train, name, l2=l2, seed=1, **config)
        cache: dict = {}
        for curvature in ("hessian", "gauss-newton"):
            for solver in ("direct", "cg"):
                start = time.perf_counter()
                result = compute_influence(policy, train, ref, curvature=curvature, solver=solver)
                seconds = time.perf_counter() - start
                order = np.argsort(result.influence)
                k = args.retrain // 3
                extremes = np.r_[order[:k], order[-k:]]
                rest = np.setdiff1d(order, extremes)
                chosen = np.random.default_rng(0).choice(rest, args.retrain - 2 * k, replace=False)
                rows = np.r_[extremes, chosen]
                key = tuple(rows)
                if key not in cache:
                    cache[key] = leave_one_out_changes(
                        policy, train, ref, rows, l2, grad_tol=1e-10, max_iter=500
                    )
                actual = cache[key]
                pearson = np.corrcoef(result.influence[rows], actual)[0, 1]
                spearman = spearmanr(result.influence[rows], actual).statistic
                print(f"{name:8} {curvature:13} {solver:7} {pearson:8.4f} {spearman:9.4f} "
                      f"{seconds:8.3f}")


if __name__ == "__main__":
    main()
