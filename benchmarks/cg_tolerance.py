"""How far the influence solve must go: seconds, Hessian-vector products and agreement with a
float64 solve for each CG tolerance, side by side on the same policy and data.

The problem is the peers benchmark's (`peers.py prepare`): the ConvNet or the 103k-parameter MLP
derived and polished on N = 7200 generated key-joint demonstrations (or more, generated), its
damped Hessian H + lambda I, every training demonstration's influence on the mean loss of M =
2292 reference demonstrations. The exact reference is a float64 CG to relative residual 1e-10.
Each tolerance runs demoscrub's default path (mixed precision: float32 CG iterations, float64
refinement to the tolerance) with the reference's lambda, interleaved ``--repeat`` times.

    .venv/bin/python benchmarks/cg_tolerance.py [--policy mlp] [--n 7200] [--tols 1e-10 1e-4]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from peers import load_problem, prepare  # noqa: E402
from scipy.stats import pearsonr, spearmanr  # noqa: E402

TOLERANCES = (1e-10, 1e-6, 1e-5, 1e-4, 1e-3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="mlp", choices=("mlp", "convnet"))
    parser.add_argument("--n", type=int, default=7200)
    parser.add_argument("--tols", nargs="+", type=float, default=list(TOLERANCES))
    parser.add_argument("--max-iter", type=int, default=300)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    from demoscrub.influence.functional import FlatPolicy
    from demoscrub.influence.scores import influence_scores

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as folder:
        info = prepare(Path(folder), args.policy, args.n, args.max_iter, args.threads)
        module, data, _, l2, damping = load_problem(Path(folder))
        exact = np.load(Path(folder) / "exact.npy")
    print(f"{args.policy}, {info['params']:,} parameters, N = {args.n:,}; derivation "
          f"{info['train_s']:.0f} s, |grad| {info['grad_norm']:.1e}; lambda {damping:.3g}; "
          f"float64 reference: {info['exact_hvps']} products; {args.threads} thread(s), load "
          f"{os.getloadavg()[0]:.2f}", flush=True)
    flat = FlatPolicy(module, l2=l2)
    theta = flat.theta()
    seconds, results = defaultdict(list), {}
    for _ in range(args.repeat):
        for tol in args.tols:
            start = time.perf_counter()
            result = influence_scores(flat, theta, *data, damping=damping, cg_tol=tol,
                                      batch_size=1 << 20)
            seconds[tol].append(time.perf_counter() - start)
            results[tol] = result
    base = np.median(seconds[args.tols[0]])
    print("\n| CG tolerance | seconds (median) | ratio | products | residual | Pearson | "
          "Spearman | sign agreement | max error / max \\|I\\| |")
    print("|---|---|---|---|---|---|---|---|---|")
    for tol in args.tols:
        d = results[tol].diagnostics
        values = results[tol].influence
        # No rescaling: the same quantity in the same convention as the reference.
        error = np.abs(values - exact).max() / np.abs(exact).max()
        print(f"| {tol:g} | {np.median(seconds[tol]):.2f} | {np.median(seconds[tol]) / base:.2f} | "
              f"{d['hessian_vector_products']} | {d['solver_residual']:.1e} | "
              f"{pearsonr(values, exact)[0]:.6f} | {spearmanr(values, exact)[0]:.6f} | "
              f"{np.mean(np.sign(values) == np.sign(exact)):.4f} | {error:.1e} |", flush=True)
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
