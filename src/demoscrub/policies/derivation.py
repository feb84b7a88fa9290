"""Policy derivation (eq. 1-2): theta_hat = argmin (1/N) sum_n L(z_n, theta) + (l2 / 2) ||theta||^2.

Influence functions assume theta_hat is a minimum, so training is full-batch and second-order
(closed-form least squares for the linear policy, L-BFGS with a strong-Wolfe line search otherwise),
in float64, and stops on the gradient norm rather than a fixed epoch count.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass

import torch
from torch import nn

from demoscrub.influence.curvature import Curvature
from demoscrub.influence.functional import FlatPolicy
from demoscrub.influence.loss import LossFn, mse
from demoscrub.influence.solvers import extreme_eigenvalues, solve_cg
from demoscrub.policies.models import LinearPolicy, Policy
from demoscrub.progress import progress_bar

CONVERGED_GRAD_NORM = 1e-5
#: Chunks of :data:`LBFGS_CHUNK` iterations without a lower held-out loss before a derivation
#: that watches one stops (``derive_policy(held_out=...)``).
PATIENCE = 4


@dataclass
class DerivationReport:
    """How close training came to a minimum."""

    train_loss: float
    grad_norm: float
    iterations: int
    converged: bool
    seconds: float
    l2: float
    held_out_loss: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def as_tensor(values) -> torch.Tensor:
    return torch.as_tensor(values, dtype=torch.float64)


def derive_policy(
    policy: nn.Module,
    states,
    actions,
    *,
    l2: float = 0.0,
    loss_fn: LossFn = mse,
    max_iter: int = 3000,
    grad_tol: float = 1e-7,
    fit_normalisation: bool = True,
    polish: bool = True,
    proximal: float = 0.0,
    precision: torch.dtype = torch.float64,
    held_out: tuple | None = None,
    quiet: bool = True,
) -> DerivationReport:
    """Train ``policy`` (a demoscrub :class:`Policy` or any module mapping a float64 state batch to
    actions) in place on (states, actions) to a minimum of the regularised objective.

    ``grad_tol`` is on the gradient norm of the objective. The policy's parameters at call time are
    the starting point (``make_policy(..., seed=...)`` makes them reproducible); with
    ``fit_normalisation=False`` the standardisation buffers are kept (as leave-one-out refits need).
    ``converged`` means a gradient norm of at most ``CONVERGED_GRAD_NORM``. ``max_iter`` caps the
    L-BFGS iterations. ``polish=False`` skips the Newton steps after L-BFGS: a good fit without the
    precise stationary point that influence functions need.

    ``proximal`` adds (proximal / 2) ||theta - theta_start||^2 to the objective, theta_start being
    the parameters at call time: the damping of the influence solve turned into an objective, so
    that a leave-one-out refit from theta_hat with it is what the damped influence predicts. The
    report's ``train_loss`` is the mean training loss alone, its ``grad_norm`` that of the whole
    objective.

    ``precision=torch.float32`` runs the L-BFGS iterations on a float32 copy of the policy, at
    about half the cost of an iteration, and hands its parameters back in float64: enough for a
    re-fit whose losses are all that is read, not for the minimum influence functions need
    (the polish, when asked for, stays in float64).

    ``held_out`` (states, actions) of demonstrations the fit must not see (the teacher's): the
    L-BFGS iterations stop once :data:`PATIENCE` chunks of :data:`LBFGS_CHUNK` pass without a
    lower mean loss on them, and the policy keeps the parameters of the lowest (early stopping;
    the report's ``iterations`` are those, its ``held_out_loss`` that loss).
    """
    start = time.perf_counter()
    s, a = as_tensor(states), as_tensor(actions)
    if fit_normalisation and isinstance(policy, Policy):
        policy.fit_normalisation(s, a)
    flat = FlatPolicy(policy, loss_fn, l2)
    objective = _Objective(flat, proximal)
    held_loss = None
    if isinstance(policy, LinearPolicy) and loss_fn is mse:
        _least_squares(policy, s, a, l2, proximal)
        iterations = 1
    elif held_out is not None:
        iterations, held_loss = _early_stopped(precision, objective, s, a, held_out, max_iter,
                                               grad_tol, quiet)
    else:
        iterations = _lbfgs_in(precision, objective, s, a, max_iter, grad_tol, quiet)
        if polish:
            iterations += _newton_polish(objective, s, a, grad_tol, quiet)
    theta = flat.theta()
    _, grad = objective.value_and_grad(theta, s, a)
    grad_norm = float(grad.norm())
    return DerivationReport(
        train_loss=float(flat.losses(theta, s, a).mean()),
        grad_norm=grad_norm,
        iterations=iterations,
        converged=grad_norm <= CONVERGED_GRAD_NORM,
        seconds=time.perf_counter() - start,
        l2=l2,
        held_out_loss=held_loss,
    )


def _early_stopped(precision, objective, s, a, held_out, max_iter, grad_tol, quiet):
    """(iterations, held-out loss) of L-BFGS stopped early on the ``held_out`` rows
    (:func:`derive_policy`); the objective's policy left at the lowest held-out loss."""
    flat = objective.flat
    hs, ha = (as_tensor(v) for v in held_out)
    steps = Steps(objective, s, a, precision, grad_tol)
    best, best_theta, best_iterations, waited = float("inf"), flat.theta(), 0, 0
    with progress_bar("deriving policy (L-BFGS, stopped early)", total=max_iter,
                      quiet=quiet) as bar:
        while steps.iterations < max_iter and waited < PATIENCE and not steps.descent.stopped:
            taken = steps.advance(min(LBFGS_CHUNK, max_iter - steps.iterations))
            steps.load()
            with torch.no_grad():
                loss = float(flat.losses(flat.theta(), hs, ha).mean())
            if loss < best:
                best, best_theta, best_iterations, waited = loss, flat.theta(), steps.iterations, 0
            else:
                waited += 1
            bar.advance(taken)
            bar.update(info=f"held-out loss {loss:.4g} (lowest {best:.4g})")
    flat.load(best_theta)
    return best_iterations, best


class _Objective:
    """The training objective of a flat policy plus the proximal term around its starting
    parameters."""

    def __init__(self, flat: FlatPolicy, proximal: float) -> None:
        self.flat, self.proximal = flat, proximal
        self.anchor = flat.theta()

    def __call__(self, theta: torch.Tensor, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        value = self.flat.objective(theta, s, a)
        if self.proximal:
            value = value + 0.5 * self.proximal * (theta - self.anchor).pow(2).sum()
        return value

    def value_and_grad(self, theta: torch.Tensor, s: torch.Tensor, a: torch.Tensor):
        theta = theta.detach().requires_grad_(True)
        value = self(theta, s, a)
        (grad,) = torch.autograd.grad(value, theta)
        return value.detach(), grad


def _least_squares(
    policy: LinearPolicy, s: torch.Tensor, a: torch.Tensor, l2: float, proximal: float = 0.0
) -> None:
    """Exact minimiser of mean_n mean_j (pi(s_n)_j - a_nj)^2 + (l2/2)||theta||^2
    + (proximal/2)||theta - theta_start||^2, per output j."""
    x = torch.cat([policy.state_norm(s), torch.ones(len(s), 1, dtype=s.dtype)], dim=1)
    y = policy.action_norm(a)
    n, k = a.shape
    scale2 = policy.action_norm.scale**2
    if l2 == 0 and proximal == 0:
        # Minimum-norm least squares: rank-deficient states (a constant or duplicated column) do
        # not make the problem fail, they only leave directions the loss does not see.
        coef = torch.linalg.lstsq(x, y, driver="gelsd").solution.T
    else:
        start = torch.cat([policy.core.weight, policy.core.bias[:, None]], dim=1).detach()
        gram = x.T @ x
        eye = torch.eye(x.shape[1], dtype=s.dtype)
        weight = n * k / (2 * scale2)
        coef = torch.stack(
            [
                torch.linalg.solve(
                    gram + ((l2 + proximal) * weight[j]) * eye,
                    x.T @ y[:, j] + proximal * weight[j] * start[j],
                )
                for j in range(k)
            ]
        )
    with torch.no_grad():
        policy.core.weight.copy_(coef[:, :-1])
        policy.core.bias.copy_(coef[:, -1])


#: The most rows the Newton polish takes its Hessian products over in one batch, whose autograd
#: graph every product of a step then reuses: on 10,000 key-joint demonstrations a product took 75
#: instead of 125 ms (batches of 8192 rows rebuild the graph each time). Beyond it, batches of 8192
#: rows bound the memory: 100,000 rows in one batch held 1.9x the memory of an L-BFGS evaluation,
#: for 7 % less time a product.
ONE_BATCH_ROWS = 2**16


def _newton_polish(
    objective: _Objective,
    s: torch.Tensor,
    a: torch.Tensor,
    grad_tol: float,
    quiet: bool,
    steps: int = 4,
    cg_iter: int = 50,
    precision: torch.dtype = torch.float64,
    batch_size: int | None = None,
) -> int:
    """Damped Newton steps (Levenberg-Marquardt on the exact Hessian, solved by CG) after L-BFGS.

    First-order methods stall far from the gradient tolerance on a network; near a minimum Newton
    steps converge quadratically, and a step is only taken when it lowers the objective. The
    proximal term's Hessian is proximal * I, so it joins the damping of the solve.

    The Hessian products run in ``precision`` over batches of ``batch_size`` rows (None: one batch
    up to :data:`ONE_BATCH_ROWS` rows). float32 products cost a third as much, but their CG makes
    less progress in its ``cg_iter`` iterations on a near-flat Hessian, and the polish stops at a
    larger gradient norm (benchmarks/README.md): float64 it is.
    """
    flat = objective.flat
    theta = flat.theta()
    value, grad = objective.value_and_grad(theta, s, a)
    if batch_size is None:
        batch_size = len(s) if len(s) <= ONE_BATCH_ROWS else 8192
    op = _hessian(flat, theta, s, a, precision, batch_size)
    top = extreme_eigenvalues(op.matvec, op.size, iters=15, dtype=precision)
    mu = 1e-3 * max(abs(v) for v in top)
    taken = 0
    with progress_bar("polishing the minimum (Newton)", total=steps, quiet=quiet) as bar:
        for _ in range(steps):
            if grad.norm() <= grad_tol:
                break
            op = _hessian(flat, theta, s, a, precision, batch_size)
            for _attempt in range(6):
                step = solve_cg(
                    op.matvec, grad.to(precision), mu + objective.proximal, tol=1e-8,
                    max_iter=cg_iter,
                ).x
                candidate = theta - step.to(theta.dtype)
                cand_value, cand_grad = objective.value_and_grad(candidate, s, a)
                if cand_value <= value and cand_grad.norm() < grad.norm():
                    theta, value, grad = candidate, cand_value, cand_grad
                    mu /= 4
                    taken += 1
                    break
                mu *= 10
            else:
                break
            bar.advance()
            bar.update(info=f"|grad| {grad.norm().item():.2g}")
    flat.load(theta)
    return taken


def _hessian(
    flat: FlatPolicy,
    theta: torch.Tensor,
    s: torch.Tensor,
    a: torch.Tensor,
    precision: torch.dtype,
    batch_size: int,
) -> Curvature:
    """The training loss's Hessian at ``theta``, on a copy of the policy in ``precision``."""
    if precision != theta.dtype:
        flat = FlatPolicy(copy.deepcopy(flat.module).to(precision), flat.loss_fn, flat.l2)
        theta, s, a = theta.to(precision), s.to(precision), a.to(precision)
    return Curvature(flat, theta, s, a, "hessian", batch_size=batch_size)


def _lbfgs_in(
    precision: torch.dtype,
    objective: _Objective,
    s: torch.Tensor,
    a: torch.Tensor,
    max_iter: int,
    grad_tol: float,
    quiet: bool,
) -> int:
    """:func:`_lbfgs` with the policy, the data and the proximal anchor in ``precision``."""
    steps = Steps(objective, s, a, precision, grad_tol)
    iterations = steps.advance(max_iter, quiet)
    steps.load()
    return iterations


class Steps:
    """L-BFGS on ``objective`` in ``precision`` (a copy of the policy, the data and the proximal
    anchor when it is not the data's), taken as many iterations at a time as asked: paused at
    multiples of :data:`LBFGS_CHUNK` it takes exactly the iterations of one uninterrupted call,
    since the optimiser keeps its history between calls. :meth:`load` writes the parameters
    reached into the objective's policy."""

    def __init__(self, objective: _Objective, s: torch.Tensor, a: torch.Tensor,
                 precision: torch.dtype, grad_tol: float) -> None:
        self.objective, self.low = objective, objective
        if precision != s.dtype:
            flat = objective.flat
            low = FlatPolicy(copy.deepcopy(flat.module).to(precision), flat.loss_fn, flat.l2)
            self.low = _Objective(low, objective.proximal)
            self.low.anchor = objective.anchor.to(precision)
            s, a = s.to(precision), a.to(precision)
        self.descent = _Descent(self.low, s, a, grad_tol)
        self.dtype = objective.flat.theta().dtype

    @property
    def iterations(self) -> int:
        """Iterations taken so far."""
        return self.descent.done

    def advance(self, iterations: int, quiet: bool = True) -> int:
        """Up to ``iterations`` more (fewer once converged); how many were taken."""
        return self.descent.run(iterations, quiet)

    def load(self) -> None:
        """The parameters reached, into the objective's policy (in its precision)."""
        if self.low is not self.objective:
            self.objective.flat.load(self.low.flat.theta().to(self.dtype))


def staged_derivation(
    policy: nn.Module, states, actions, *, l2: float, loss_fn: LossFn = mse,
    grad_tol: float = 1e-7, precision: torch.dtype = torch.float32,
) -> Steps | None:
    """:func:`derive_policy` with ``fit_normalisation=False`` and ``polish=False``, in steps:
    ``advance(n)`` then ``load()`` leaves ``policy`` as ``derive_policy(..., max_iter=n)`` would
    (for ``n`` a multiple of :data:`LBFGS_CHUNK` when paused in between). None when the policy
    is solved in closed form instead (a linear policy's least squares, done here)."""
    s, a = as_tensor(states), as_tensor(actions)
    objective = _Objective(FlatPolicy(policy, loss_fn, l2), 0.0)
    if isinstance(policy, LinearPolicy) and loss_fn is mse:
        _least_squares(policy, s, a, l2)
        return None
    return Steps(objective, s, a, precision, grad_tol)


def fixed_features(module: nn.Module, states: torch.Tensor):
    """(inputs, predict) with ``predict(inputs) == module(states)``: a demoscrub policy's features
    computed once and its :meth:`~Policy.head`, where the features hold no trainable parameter (so
    every training step skips them: the key-joint normalisation of ``nao-imitation`` was 15 % of
    a step on 10,000 demonstrations), else the states and the module."""
    if isinstance(module, Policy):
        features = module.features(states)
        if not features.requires_grad:
            return features, module.head
    return states, module


#: L-BFGS iterations per call of the optimiser, between updates of the progress bar.
LBFGS_CHUNK = 50


def _lbfgs(
    objective: _Objective,
    s: torch.Tensor,
    a: torch.Tensor,
    max_iter: int,
    grad_tol: float,
    quiet: bool,
) -> int:
    return _Descent(objective, s, a, grad_tol).run(max_iter, quiet)


class _Descent:
    """Full-batch L-BFGS (strong-Wolfe line search) on an objective, resumable: :meth:`run`
    continues with the optimiser's history."""

    def __init__(self, objective: _Objective, s: torch.Tensor, a: torch.Tensor,
                 grad_tol: float) -> None:
        flat = objective.flat
        self.params = params = [p for p in flat.module.parameters() if p.requires_grad]
        anchor = objective.anchor.split(flat.numels)
        self.grad_tol, self.done, self.stopped = grad_tol, 0, False
        self.optimizer = optimizer = torch.optim.LBFGS(
            params,
            lr=1.0,
            max_iter=LBFGS_CHUNK,
            history_size=50,
            tolerance_grad=grad_tol,
            tolerance_change=0.0,
            line_search_fn="strong_wolfe",
        )
        inputs, predict = fixed_features(flat.module, s)

        def closure() -> torch.Tensor:
            optimizer.zero_grad()
            loss = flat.loss_fn(predict(inputs), a).mean()
            if flat.l2:
                loss = loss + 0.5 * flat.l2 * sum(p.pow(2).sum() for p in params)
            if objective.proximal:
                loss = loss + 0.5 * objective.proximal * sum(
                    (p - p0.view_as(p)).pow(2).sum() for p, p0 in zip(params, anchor, strict=True)
                )
            loss.backward()
            return loss

        self.closure = closure

    def run(self, max_iter: int, quiet: bool) -> int:
        """Up to ``max_iter`` more iterations; how many were taken."""
        done, params, optimizer = 0, self.params, self.optimizer
        group = optimizer.param_groups[0]
        with progress_bar("deriving policy (L-BFGS)", total=max_iter, quiet=quiet) as bar:
            while done < max_iter and not self.stopped:
                # The last call is shorter, so that max_iter is the budget however it divides.
                chunk = min(LBFGS_CHUNK, max_iter - done)
                group["max_iter"], group["max_eval"] = chunk, chunk * 5 // 4
                before = optimizer.state[params[0]].get("n_iter", 0)
                loss = optimizer.step(self.closure)
                after = optimizer.state[params[0]].get("n_iter", 0)
                step = max(after - before, 1)
                done += step
                grad_norm = torch.cat([p.grad.reshape(-1) for p in params]).norm()
                bar.advance(step)
                bar.update(info=f"loss {loss.item():.4g} |grad| {grad_norm.item():.2g}")
                # L-BFGS stopped early inside step(): converged or no further progress possible.
                self.stopped = bool(grad_norm <= self.grad_tol) or after - before < chunk
        self.done += done
        return done
