"""Inverse-curvature solvers for s = (H + lambda I)^{-1} b: direct, conjugate gradient, LiSSA.

Each returns a :class:`Solution` with the diagnostics the result must carry. The iterative ones
need only products with H, so they work for any number of parameters; :func:`solve_refined` runs
them in float32 and refines the result against the float64 operator.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from scipy.linalg import eigh_tridiagonal

SOLVERS = ("direct", "cg", "lissa")
MatVec = Callable[[torch.Tensor], torch.Tensor]


@dataclass
class Solution:
    """The solve's result and how much to trust it."""

    x: torch.Tensor
    solver: str
    damping: float
    residual: float
    iterations: int
    min_eigenvalue: float | None = None
    max_eigenvalue: float | None = None
    n_negative: int | None = None
    #: (smallest, largest) Ritz value of H from the CG iterations' Lanczos tridiagonal: estimates
    #: of the spectrum's extremes that cost no extra products.
    ritz: tuple[float, float] | None = None


def relative_residual(matvec: MatVec, x: torch.Tensor, b: torch.Tensor, damping: float) -> float:
    """||(H + lambda I) x - b|| / ||b||."""
    r = matvec(x) + damping * x - b
    return float(r.norm() / b.norm().clamp_min(1e-300))


def extreme_eigenvalues(
    matvec: MatVec,
    size: int,
    iters: int = 30,
    seed: int = 0,
    tol: float = 1e-4,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> tuple[float, float]:
    """Smallest and largest eigenvalue of a symmetric operator by Lanczos from a seeded start.

    Lanczos (with full reorthogonalisation) finds the extremes of the spectrum in far fewer
    products than power iteration; it stops once the largest Ritz value changes by less than
    ``tol`` (relative) or after ``iters`` products.
    """
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(size, generator=g, dtype=torch.float64).to(device=device, dtype=dtype)
    q /= q.norm()
    basis, alphas, betas = [q], [], []
    ritz = torch.zeros(1, dtype=torch.float64)
    previous = None
    for _ in range(iters):
        w = matvec(q)
        alphas.append(float(q.dot(w)))
        stacked = torch.stack(basis)
        w = w - stacked.T @ (stacked @ w)
        w = w - stacked.T @ (stacked @ w)  # twice: one pass loses orthogonality in float arithmetic
        tridiagonal = torch.diag(torch.tensor(alphas, dtype=torch.float64))
        if betas:
            off = torch.tensor(betas, dtype=torch.float64)
            tridiagonal += torch.diag(off, 1) + torch.diag(off, -1)
        ritz = torch.linalg.eigvalsh(tridiagonal)
        top = float(ritz.abs().max())
        if previous is not None and abs(top - previous) < tol * top:
            break
        previous = top
        beta = float(w.norm())
        if beta <= 1e-12 * max(top, 1e-300):
            break  # an invariant subspace: the Ritz values are exact
        betas.append(beta)
        q = w / beta
        basis.append(q)
    return float(ritz[0]), float(ritz[-1])


def solve_direct(matrix: torch.Tensor, b: torch.Tensor, damping: float) -> Solution:
    """Eigendecomposition solve. Negative eigenvalues (a saddle or numerical noise) are replaced by
    their magnitude, so every direction is damped and the solve stays well defined; their number and
    the smallest eigenvalue are reported."""
    eigvals, eigvecs = torch.linalg.eigh(matrix)
    safe = eigvals.abs() + damping
    x = eigvecs @ ((eigvecs.T @ b) / safe)
    residual = float((matrix @ x + damping * x - b).norm() / b.norm().clamp_min(1e-300))
    return Solution(
        x=x,
        solver="direct",
        damping=damping,
        residual=residual,
        iterations=1,
        min_eigenvalue=float(eigvals[0]),
        max_eigenvalue=float(eigvals[-1]),
        n_negative=int((eigvals < 0).sum()),
    )


def cg_ritz_values(steps: list[float], ratios: list[float], damping: float) -> tuple[float, float]:
    """(smallest, largest) eigenvalue of the Lanczos tridiagonal that CG's step sizes alpha_j and
    residual ratios beta_j define, minus the damping: Ritz values of H itself."""
    k = len(steps)
    alpha = np.asarray(steps)
    beta = np.asarray(ratios[: k - 1])
    diagonal = 1.0 / alpha
    diagonal[1:] += beta / alpha[:-1]
    off = np.sqrt(beta) / alpha[:-1]
    values = eigh_tridiagonal(diagonal, off, eigvals_only=True)
    return float(values[0] - damping), float(values[-1] - damping)


def solve_cg(
    matvec: MatVec,
    b: torch.Tensor,
    damping: float,
    tol: float = 1e-10,
    max_iter: int = 1000,
    true_residual: bool = True,
) -> Solution:
    """Conjugate gradient on (H + lambda I) x = b with Hessian-vector products only.

    Stops at relative residual ``tol``; on negative curvature along a search direction (possible for
    an exact Hessian away from a minimum) it stops and reports it via ``min_eigenvalue``. The
    iterations' coefficients give Ritz estimates of H's extreme eigenvalues for free. With
    ``true_residual=False`` the reported residual is CG's recurrence instead of one more product
    (for inner solves whose caller measures the residual itself). (K-FAC as a preconditioner was
    measured to need more products, not fewer: benchmarks/README.md.)
    """
    x = torch.zeros_like(b)
    r = b.clone()
    p = r.clone()
    rr = r.dot(r)
    b_norm = b.norm().clamp_min(1e-300)
    negative: float | None = None
    steps: list[float] = []
    ratios: list[float] = []
    iterations = 0
    for iterations in range(1, max_iter + 1):  # noqa: B007
        ap = matvec(p) + damping * p
        curvature = p.dot(ap)
        if curvature <= 0:
            negative = float(curvature / p.dot(p))
            break
        step = rr / curvature
        steps.append(float(step))
        x = x + step * p
        r = r - step * ap
        rr_new = r.dot(r)
        ratios.append(float(rr_new / rr))
        if rr_new.sqrt() / b_norm < tol:
            break
        p = r + (rr_new / rr) * p
        rr = rr_new
    if true_residual:
        residual = relative_residual(matvec, x, b, damping)
    else:
        residual = float(r.norm() / b_norm)
    return Solution(
        x=x,
        solver="cg",
        damping=damping,
        residual=residual,
        iterations=iterations,
        min_eigenvalue=negative,
        ritz=cg_ritz_values(steps, ratios, damping) if steps else None,
    )


def solve_refined(
    matvec: MatVec,
    b: torch.Tensor,
    damping: float,
    inner: Callable[[torch.Tensor], Solution],
    tol: float,
    max_rounds: int = 8,
) -> Solution:
    """Iterative refinement: corrections from a cheap inner solve on the residual computed with
    the full-precision ``matvec``, until that residual is below ``tol``.

    With CG on a float32 copy of the operator as ``inner`` (a quarter of the float64 cost per
    product on a CPU), the result is as accurate as a float64 CG to the same tolerance.
    """
    x = torch.zeros_like(b)
    r = b.clone()
    b_norm = b.norm().clamp_min(1e-300)
    iterations, negative, residual, ritz = 0, None, 1.0, None
    for _ in range(max_rounds):
        step = inner(r)
        iterations += step.iterations
        ritz = ritz or step.ritz
        x = x + step.x
        r = b - (matvec(x) + damping * x)
        residual = float(r.norm() / b_norm)
        if step.min_eigenvalue is not None:
            negative = step.min_eigenvalue
            break
        if residual <= tol:
            break
    return Solution(
        x=x,
        solver="cg",
        damping=damping,
        residual=residual,
        iterations=iterations,
        min_eigenvalue=negative,
        ritz=ritz,
    )


def solve_lissa(
    matvec: MatVec,
    b: torch.Tensor,
    damping: float,
    scale: float,
    depth: int = 20000,
    tol: float = 1e-6,
    check_every: int = 100,
) -> Solution:
    """LiSSA (Agarwal et al. 2017): the truncated Neumann series of (H + lambda I)^{-1}.

    h_j = b + h_{j-1} - (H + lambda I) h_{j-1} / scale converges to scale (H + lambda I)^{-1} b when
    ``scale`` exceeds the largest eigenvalue; it contracts by (1 - lambda_min / scale) per step.
    """
    h = b.clone()
    iterations = 0
    for iterations in range(1, depth + 1):  # noqa: B007
        h = b + h - (matvec(h) + damping * h) / scale
        if iterations % check_every == 0 and relative_residual(matvec, h / scale, b, damping) < tol:
            break
    x = h / scale
    return Solution(
        x=x,
        solver="lissa",
        damping=damping,
        residual=relative_residual(matvec, x, b, damping),
        iterations=iterations,
    )
