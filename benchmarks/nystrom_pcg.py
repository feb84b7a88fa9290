"""Would a Nystrom preconditioner pay for itself? Hessian-vector products of plain CG against
CG preconditioned by a randomised Nystrom approximation of rank l (l products for the sketch, then
the preconditioned iterations), on the peers' problem (`peers.py prepare`), the float32 operator
demoscrub's inner solve uses, each to the same relative residual; errors against a float64 CG to
1e-10. Products are counted, not timed: they are the cost, whatever the load.

    .venv/bin/python benchmarks/nystrom_pcg.py [--policy convnet] [--ranks 10 20 40 80]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from peers import load_problem, prepare  # noqa: E402


def nystrom(matvec, size: int, rank: int, seed: int):
    """(U, eigenvalues) of a rank-``rank`` Nystrom approximation of the operator (float64 algebra
    on a float32 sketch, with the stabilising shift)."""
    generator = torch.Generator().manual_seed(seed)
    omega = torch.linalg.qr(torch.randn(size, rank, generator=generator, dtype=torch.float64))[0]
    sketch = torch.stack([matvec(omega[:, i].float()).double() for i in range(rank)], 1)
    shift = np.finfo(np.float32).eps * float(sketch.norm())
    shifted = sketch + shift * omega
    factor = torch.linalg.cholesky(omega.T @ shifted)
    b = torch.linalg.solve_triangular(factor, shifted.T, upper=False).T
    u, sigma, _ = torch.linalg.svd(b, full_matrices=False)
    return u.float(), (sigma**2 - shift).clamp_min(0).float()


def pcg(matvec, b, damping, apply, tol, max_iter=1000):
    """Preconditioned CG on (H + damping I) x = b; (x, iterations)."""
    x = torch.zeros_like(b)
    r = b.clone()
    z = apply(r)
    p = z.clone()
    rz = r.dot(z)
    for k in range(1, max_iter + 1):
        ap = matvec(p) + damping * p
        step = rz / p.dot(ap)
        x = x + step * p
        r = r - step * ap
        if r.norm() / b.norm() < tol:
            return x, k
        z = apply(r)
        rz, previous = r.dot(z), rz
        p = z + (rz / previous) * p
    return x, max_iter


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="convnet", choices=("mlp", "convnet"))
    parser.add_argument("--ranks", nargs="+", type=int, default=[10, 20, 40, 80])
    parser.add_argument("--tols", nargs="+", type=float, default=[1e-3, 1e-4])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    from demoscrub.influence.curvature import Curvature
    from demoscrub.influence.functional import FlatPolicy
    from demoscrub.influence.scores import mean_gradient, single_precision
    from demoscrub.influence.solvers import solve_cg

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as folder:
        prepare(Path(folder), args.policy, 7200, 300, 1)
        module, (ts, ta, rs, ra), _, l2, damping = load_problem(Path(folder))
    flat = FlatPolicy(module, l2=l2)
    theta = flat.theta()
    exact_op = Curvature(flat, theta, ts, ta, batch_size=1 << 20)
    op = single_precision(flat, theta, exact_op)
    b = mean_gradient(flat, theta, rs, ra, 1 << 20)
    b = b / b.norm()
    exact = solve_cg(exact_op.matvec, b, damping, 1e-10, 2000).x

    def error(x: torch.Tensor) -> float:
        return float((x.double() - exact).norm() / exact.norm())

    print(f"{args.policy}, {theta.numel():,} parameters, lambda {damping:.3g}")
    print("\n| method | tolerance | sketch products | CG products | total | error vs float64 |")
    print("|---|---|---|---|---|---|")
    for tol in args.tols:
        op.n_products = 0
        x = solve_cg(op.matvec, b.float(), damping, tol, 2000, False).x
        print(f"| CG | {tol:g} | 0 | {op.n_products} | {op.n_products} | {error(x):.1e} |")
    for rank in args.ranks:
        op.n_products = 0
        u, values = nystrom(op.matvec, theta.numel(), rank, args.seed)
        sketched = op.n_products
        smallest = float(values[-1])

        def apply(r, u=u, values=values, smallest=smallest):
            c = u.T @ r
            return u @ (c * (smallest + damping) / (values + damping)) + (r - u @ c)

        for tol in args.tols:
            op.n_products = 0
            x, _ = pcg(op.matvec, b.float(), damping, apply, tol)
            print(f"| Nystrom rank {rank} | {tol:g} | {sketched} | {op.n_products} | "
                  f"{sketched + op.n_products} | {error(x):.1e} |", flush=True)


if __name__ == "__main__":
    main()
