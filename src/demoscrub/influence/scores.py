"""Influence of every training demonstration on the reference loss (eq. 3-11).

    I_n = L_ref(theta_hat_{-n}) - L_ref(theta_hat)
        ~= (1/N) grad L_ref(theta_hat)^T H^{-1} grad L(z_n)

positive = helpful, negative = bad. One damped solve s = (H + lambda I)^{-1} grad L_ref, then all N
influences as the directional derivative (JVP) of the per-demonstration loss vector along s,
batch by batch: memory stays O(K + batch), no N x K matrix of per-sample gradients is formed.

Everything reads the training and reference sets as :class:`Batches`, so either may be streamed
from disk or hold one process's shard (``reduce`` then sums over the processes, see
:mod:`demoscrub.influence.distributed`).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from demoscrub.influence.curvature import Batches, Curvature, Reduce, no_reduce
from demoscrub.influence.functional import FlatPolicy
from demoscrub.influence.kfac import fit_kfac
from demoscrub.influence.solvers import (
    SOLVERS,
    Solution,
    extreme_eigenvalues,
    solve_cg,
    solve_direct,
    solve_lissa,
    solve_refined,
)
from demoscrub.progress import progress_bar

DIRECT_MAX_PARAMS = 500
#: A solve that ends above this relative residual did not solve: its influences are not to be
#: trusted, and the result says so.
TRUSTED_RESIDUAL = 1e-2
DEFAULT_DAMPING_REL = 1e-3
DEFAULT_CG_TOL = 1e-3
FLOAT32_CG_TOL = 1e-5
PRECISIONS = ("mixed", "double")
KRONECKER_SOLVER = "ekfac"
ALL_SOLVERS = (*SOLVERS, KRONECKER_SOLVER)


@dataclass
class InfluenceResult:
    """Per-demonstration influences and the diagnostics of how they were computed."""

    influence: np.ndarray
    diagnostics: dict = field(default_factory=dict)

    @property
    def negative(self) -> np.ndarray:
        return self.influence < 0


def _batches(states, actions, batch_size, batches, theta) -> Batches:
    if batches is not None:
        return batches
    return Batches.of(states, actions, batch_size, theta.device, theta.dtype)


def mean_gradient(
    flat: FlatPolicy,
    theta: torch.Tensor,
    states: torch.Tensor | None = None,
    actions: torch.Tensor | None = None,
    batch_size: int = 8192,
    *,
    batches: Batches | None = None,
    n_total: int | None = None,
    reduce: Reduce = no_reduce,
) -> torch.Tensor:
    """Gradient of the mean loss over (states, actions) at theta, accumulated over batches.

    With ``n_total`` and ``reduce`` the batches are one shard and the mean is over all shards."""
    batches = _batches(states, actions, batch_size, batches, theta)
    total = torch.zeros_like(theta)
    for _, s, a in batches:
        t = theta.detach().requires_grad_(True)
        (g,) = torch.autograd.grad(flat.losses(t, s, a).sum(), t)
        total += g
    return reduce(total) / (batches.n if n_total is None else n_total)


def directional_losses(
    flat: FlatPolicy,
    theta: torch.Tensor,
    direction: torch.Tensor,
    states: torch.Tensor | None = None,
    actions: torch.Tensor | None = None,
    batch_size: int = 8192,
    quiet: bool = True,
    *,
    batches: Batches | None = None,
) -> torch.Tensor:
    """grad L(z_n, theta)^T direction for every demonstration: the JVP of the loss vector, per
    batch.

    The JVP J d is taken as the gradient, with respect to u, of (J^T u)^T d (two reverse passes):
    the same numbers as forward mode, without forward-mode autodiff's one-off set-up, which cost
    2 to 6 s in every new process here, many times the pass itself. Returns a float64 CPU vector,
    the only N-sized array of the computation."""
    batches = _batches(states, actions, batch_size, batches, theta)
    out = torch.empty(batches.n, dtype=torch.float64)
    with progress_bar("influence (JVP)", total=batches.n, quiet=quiet) as bar:
        for start, s, a in batches:
            t = theta.detach().requires_grad_(True)
            losses = flat.losses(t, s, a)
            u = torch.zeros_like(losses, requires_grad=True)
            (transposed,) = torch.autograd.grad(losses, t, u, create_graph=True)
            (tangent,) = torch.autograd.grad(transposed, u, direction)
            out[start : start + len(s)] = tangent.detach().to("cpu", torch.float64)
            bar.advance(len(s))
    return out


def choose_damping(
    curvature: Curvature, damping: float | None, damping_rel: float
) -> tuple[float, float, float]:
    """The documented rule: lambda = damping_rel * (largest eigenvalue magnitude of H), unless
    given. The extremes of the spectrum come from Lanczos on Hessian-vector products.

    Returns (lambda, smallest eigenvalue estimate, largest eigenvalue magnitude)."""
    low, high = extreme_eigenvalues(
        curvature.matvec, curvature.size, dtype=curvature.theta.dtype, device=curvature.theta.device
    )
    top = max(abs(low), abs(high))
    return (damping_rel * top if damping is None else damping), low, top


def resolve_solver(solver: str, n_params: int) -> str:
    """The solver ``auto`` stands for: direct up to 500 parameters, else conjugate gradient."""
    if solver == "auto":
        solver = "direct" if n_params <= DIRECT_MAX_PARAMS else "cg"
    if solver not in ALL_SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; expected auto or one of {ALL_SOLVERS}")
    return solver


def single_precision(flat: FlatPolicy, theta: torch.Tensor, curvature: Curvature) -> Curvature:
    """A float32 copy of ``curvature`` (policy, parameters and batches cast) for inner solves."""
    f32 = torch.float32
    flat32 = FlatPolicy(copy.deepcopy(flat.module).to(f32), flat.loss_fn, flat.l2)
    batches = replace(curvature.batches, dtype=f32)
    return Curvature(
        flat32,
        theta.to(f32),
        None,
        None,
        curvature.kind,
        batches=batches,
        n_total=curvature.n,
        reduce=curvature.reduce,
    )


def solve(
    curvature: Curvature,
    b: torch.Tensor,
    solver: str = "auto",
    damping: float | None = None,
    damping_rel: float = DEFAULT_DAMPING_REL,
    cg_tol: float = 1e-10,
    cg_max_iter: int = 2000,
    inner: Curvature | None = None,
) -> Solution:
    """s = (H + lambda I)^{-1} b with the chosen solver.

    ``auto``: direct up to 500 parameters, else conjugate gradient. ``inner``, a float32 copy of
    the operator, makes CG mixed-precision: lambda and the CG iterations use it, and iterative
    refinement against ``curvature`` brings the residual down to ``cg_tol``. ``ekfac`` applies the
    EK-FAC approximation of the inverse instead of solving: no Hessian-vector products beyond
    choosing lambda, at the cost of fidelity (measured in benchmarks/README.md).
    """
    solver = resolve_solver(solver, curvature.size)
    if solver == "direct":
        matrix = curvature.dense()
        top = float(torch.linalg.eigvalsh(matrix).abs().max())
        lam = damping_rel * top if damping is None else damping
        return solve_direct(matrix, b, lam)
    fast = curvature if inner is None else inner
    if damping is not None and solver == "cg":
        # lambda is given and CG needs no spectrum: its own Ritz values report the extremes.
        lam, low, top = damping, None, None
    else:
        lam, low, top = choose_damping(fast, damping, damping_rel)
    if solver == "lissa":
        solution = solve_lissa(curvature.matvec, b, lam, scale=1.05 * (top + lam))
    elif solver == KRONECKER_SOLVER:
        kfac = fit_kfac(
            curvature.flat,
            curvature.theta,
            curvature.batches,
            n_total=curvature.n,
            reduce=curvature.reduce,
        )
        x = kfac.inverse(b, lam)
        residual = float((curvature.matvec(x) + lam * x - b).norm() / b.norm().clamp_min(1e-300))
        solution = Solution(x, KRONECKER_SOLVER, lam, residual, iterations=0)
    else:

        def cg(op: Curvature, r: torch.Tensor, tol: float, true_residual: bool) -> Solution:
            scale = r.norm().clamp_min(1e-300)
            dtype = op.theta.dtype
            step = solve_cg(
                op.matvec, (r / scale).to(dtype), lam, tol, cg_max_iter, true_residual
            )
            step.x = step.x.to(r.dtype) * scale
            return step

        if inner is None:
            solution = cg(curvature, b, cg_tol, true_residual=True)
        else:
            # Half the outer tolerance, so one round usually suffices; but no tighter than
            # float32 arithmetic allows: tighter outer tolerances take more rounds instead.
            inner_tol = max(0.5 * cg_tol, FLOAT32_CG_TOL)
            # The refinement measures the float64 residual: the inner solve need not.
            solution = solve_refined(
                curvature.matvec, b, lam, lambda r: cg(inner, r, inner_tol, False), cg_tol
            )
    if top is None and solution.ritz is not None:
        low, top = solution.ritz[0], abs(solution.ritz[1])
    solution.max_eigenvalue = top
    if solution.min_eigenvalue is None:
        solution.min_eigenvalue = low
    return solution


def influence_scores(
    flat: FlatPolicy,
    theta: torch.Tensor,
    train_states: torch.Tensor,
    train_actions: torch.Tensor,
    ref_states: torch.Tensor,
    ref_actions: torch.Tensor,
    *,
    curvature: str = "hessian",
    solver: str = "auto",
    damping: float | None = None,
    damping_rel: float = DEFAULT_DAMPING_REL,
    batch_size: int = 8192,
    quiet: bool = True,
    **options,
) -> InfluenceResult:
    """Every training demonstration's influence I_n on the mean reference loss (eq. 11).

    The tensors may live on any device; the policy's parameters are moved to theta's device.
    ``options`` go to :func:`streamed_influence` (``cg_tol``, ``precision``)."""
    device, dtype = theta.device, theta.dtype
    return streamed_influence(
        flat,
        theta,
        Batches.of(train_states, train_actions, batch_size, device, dtype),
        Batches.of(ref_states, ref_actions, batch_size, device, dtype),
        curvature=curvature,
        solver=solver,
        damping=damping,
        damping_rel=damping_rel,
        quiet=quiet,
        **options,
    )


def streamed_influence(
    flat: FlatPolicy,
    theta: torch.Tensor,
    train: Batches,
    reference: Batches,
    *,
    curvature: str = "hessian",
    solver: str = "auto",
    damping: float | None = None,
    damping_rel: float = DEFAULT_DAMPING_REL,
    cg_tol: float = DEFAULT_CG_TOL,
    precision: str = "mixed",
    n_train: int | None = None,
    n_reference: int | None = None,
    reduce: Reduce = no_reduce,
    quiet: bool = True,
) -> InfluenceResult:
    """I_n for the demonstrations of ``train``, streamed batch by batch.

    ``n_train``, ``n_reference`` and ``reduce`` describe a sharded run: the sets are this
    process's shards, the counts are over all processes and ``reduce`` sums over them; the
    returned influences are this shard's.
    """
    timings: dict[str, float] = {}
    start = time.perf_counter()
    theta = theta.detach()
    n = train.n if n_train is None else n_train
    n_ref = reference.n if n_reference is None else n_reference
    ref_grad = mean_gradient(flat, theta, batches=reference, n_total=n_ref, reduce=reduce)
    train_grad = mean_gradient(flat, theta, batches=train, n_total=n, reduce=reduce)
    train_grad = train_grad + flat.l2 * theta
    timings["gradients"] = time.perf_counter() - start

    t0 = time.perf_counter()
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; expected one of {PRECISIONS}")
    op = Curvature(flat, theta, None, None, curvature, batches=train, n_total=n, reduce=reduce)
    solver = resolve_solver(solver, op.size)
    mixed = precision == "mixed" and solver == "cg" and theta.dtype == torch.float64
    inner = single_precision(flat, theta, op) if mixed else None
    solution = solve(
        op,
        ref_grad,
        solver,
        damping,
        damping_rel,
        cg_tol,
        inner=inner,
    )
    timings["solve"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    influence = directional_losses(flat, theta, solution.x, batches=train, quiet=quiet) / n
    timings["jvp"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - start
    diagnostics = {
        "curvature": curvature,
        "solver": solution.solver,
        "damping": solution.damping,
        "damping_rule": "given" if damping is not None else f"{damping_rel:g} * largest eigenvalue",
        "solver_residual": solution.residual,
        "solver_iterations": solution.iterations,
        "hessian_vector_products": op.n_products + (0 if inner is None else inner.n_products),
        "precision": "float32 CG, float64 refinement" if mixed else str(theta.dtype),
        "min_eigenvalue": solution.min_eigenvalue,
        "max_eigenvalue": solution.max_eigenvalue,
        "n_negative_eigenvalues": solution.n_negative,
        "grad_norm": float(train_grad.norm()),
        "ref_grad_norm": float(ref_grad.norm()),
        "n_params": flat.n_params,
        "n_train": n,
        "n_reference": n_ref,
        "device": str(theta.device),
        "seconds": timings,
        "warnings": solve_warnings(solution),
    }
    return InfluenceResult(influence.numpy(), diagnostics)


def solve_warnings(solution: Solution) -> list[str]:
    """What a user must hear about the solve: it stopped far from the solution (CG meets
    negative curvature when theta is not a minimum and lambda is smaller than the most negative
    eigenvalue)."""
    if solution.residual <= TRUSTED_RESIDUAL:
        return []
    reason = ""
    if solution.min_eigenvalue is not None and solution.min_eigenvalue < 0:
        reason = (f" on negative curvature (estimate {solution.min_eigenvalue:.2g}): H + lambda I "
                  "is not positive definite, theta is probably not a minimum")
    return [f"the {solution.solver} solve stopped at relative residual {solution.residual:.2g}"
            f"{reason}; the influences are unreliable: derive the policy further, raise "
            "--damping or use --curvature gauss-newton"]
