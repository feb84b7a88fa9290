"""Streamed influence (batches read on demand) equals the one-batch computation; the solver
pieces it relies on (Lanczos, mixed-precision refinement) meet their closed forms."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import make_sets

from demoscrub.influence.curvature import Batches
from demoscrub.influence.functional import FlatPolicy
from demoscrub.influence.scores import influence_scores, streamed_influence
from demoscrub.influence.solvers import extreme_eigenvalues, solve_cg, solve_refined
from demoscrub.pipeline import fit_policy

TIGHT = {"solver": "cg", "precision": "double", "cg_tol": 1e-12}


@pytest.fixture(scope="module")
def problem():
    train, ref, _ = make_sets(n_train=260, n_ref=90, seed=6)
    policy, _ = fit_policy(train, "mlp", hidden=(8,), max_iter=200)
    flat = FlatPolicy(policy.module, l2=1e-4)
    as_t = torch.as_tensor
    return flat, as_t(train.states), as_t(train.actions), as_t(ref.states), as_t(ref.actions)


class Recorder:
    """A batch reader that keeps the data out of the consumer's hands and logs every read."""

    def __init__(self, states, actions):
        self.states, self.actions, self.reads = states, actions, []

    def __call__(self, start, stop):
        self.reads.append(stop - start)
        return self.states[start:stop].clone(), self.actions[start:stop].clone()


@pytest.mark.parametrize("kind", ["hessian", "gauss-newton"])
def test_streamed_batches_equal_the_one_batch_path(problem, kind):
    flat, s, a, rs, ra = problem
    theta = flat.theta()
    one = influence_scores(flat, theta, s, a, rs, ra, curvature=kind, batch_size=10_000, **TIGHT)
    reader = Recorder(s, a)
    streamed = streamed_influence(
        flat,
        theta,
        Batches(len(s), 64, reader),
        Batches.of(rs, ra, 32),
        curvature=kind,
        **TIGHT,
    )
    np.testing.assert_allclose(streamed.influence, one.influence, rtol=1e-9, atol=1e-15)
    assert max(reader.reads) <= 64  # never more than one batch of demonstrations at a time
    assert len(reader.reads) > 5 * len(Batches(len(s), 64, reader))  # re-read for every product


def test_mixed_precision_reaches_the_float64_tolerance(problem):
    flat, s, a, rs, ra = problem
    theta = flat.theta()
    exact = influence_scores(flat, theta, s, a, rs, ra, **TIGHT)
    mixed = influence_scores(flat, theta, s, a, rs, ra, solver="cg")
    d = mixed.diagnostics
    assert d["precision"].startswith("float32") and d["solver_residual"] <= 1e-3
    assert np.corrcoef(mixed.influence, exact.influence)[0, 1] > 0.9999
    tighter = influence_scores(flat, theta, s, a, rs, ra, solver="cg", cg_tol=1e-10)
    assert tighter.diagnostics["solver_residual"] <= 1e-10  # float32 inner CG, float64 refinement
    difference = np.linalg.norm(tighter.influence - exact.influence)
    assert difference < 1e-7 * np.linalg.norm(exact.influence)


def symmetric(eigenvalues, seed=0):
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(len(eigenvalues), len(eigenvalues), generator=g,
                                       dtype=torch.float64))
    return q @ torch.diag(torch.as_tensor(eigenvalues, dtype=torch.float64)) @ q.T


def test_lanczos_finds_both_ends_of_the_spectrum():
    eigenvalues = np.r_[-0.5, np.linspace(0.1, 3.0, 60), 10.0]
    m = symmetric(eigenvalues)
    products = []

    def matvec(v):
        products.append(1)
        return m @ v

    low, high = extreme_eigenvalues(matvec, len(m), iters=len(m), tol=0.0)
    assert low == pytest.approx(-0.5, rel=1e-10) and high == pytest.approx(10.0, rel=1e-10)
    products.clear()
    _, high = extreme_eigenvalues(matvec, len(m))  # stops once the largest has converged
    assert high == pytest.approx(10.0, rel=1e-6) and len(products) < 20


def test_refinement_of_a_float32_cg_gives_the_float64_solution():
    m = symmetric(np.geomspace(1e-2, 10.0, 50), seed=1)
    b = torch.linspace(-1, 1, 50, dtype=torch.float64)
    m32 = m.float()

    def inner(r):
        step = solve_cg(lambda v: m32 @ v, r.float(), 0.0, tol=1e-4)
        step.x = step.x.double()
        return step

    refined = solve_refined(lambda v: m @ v, b, 0.0, inner, tol=1e-12)
    np.testing.assert_allclose(refined.x, torch.linalg.solve(m, b), rtol=1e-10)
    assert refined.residual <= 1e-12


def test_cg_ritz_values_are_the_spectrum_ends_once_the_space_is_spanned():
    rng = np.random.default_rng(4)
    q, _ = np.linalg.qr(rng.normal(size=(12, 12)))
    eigenvalues = np.linspace(-0.5, 9.0, 12)  # H indefinite; H + lambda I positive
    h = torch.as_tensor(q @ np.diag(eigenvalues) @ q.T)
    b = torch.as_tensor(rng.normal(size=12))
    solution = solve_cg(lambda v: h @ v, b, damping=1.0, tol=1e-14, max_iter=12)
    low, high = solution.ritz
    assert low == pytest.approx(-0.5, abs=1e-8) and high == pytest.approx(9.0, rel=1e-8)


def test_given_damping_skips_the_lanczos_pass_and_keeps_the_result(problem):
    flat, s, a, rs, ra = problem
    theta = flat.theta()
    chosen = influence_scores(flat, theta, s, a, rs, ra, solver="cg", cg_tol=1e-8)
    lam = chosen.diagnostics["damping"]
    given = influence_scores(flat, theta, s, a, rs, ra, solver="cg", cg_tol=1e-8, damping=lam)
    np.testing.assert_allclose(given.influence, chosen.influence, rtol=1e-6, atol=1e-12)
    saved = (chosen.diagnostics["hessian_vector_products"]
             - given.diagnostics["hessian_vector_products"])
    assert saved >= 5
    # The CG's own Ritz estimate of the largest eigenvalue replaces Lanczos's.
    assert given.diagnostics["max_eigenvalue"] == pytest.approx(
        chosen.diagnostics["max_eigenvalue"], rel=1e-2
    )


def test_a_solve_stopped_on_negative_curvature_says_so():
    """CG stops where H + lambda I is not positive definite; the result carries a warning."""
    from demoscrub.influence.scores import TRUSTED_RESIDUAL, solve_warnings
    from demoscrub.influence.solvers import Solution

    rng = np.random.default_rng(5)
    q, _ = np.linalg.qr(rng.normal(size=(10, 10)))
    h = torch.as_tensor(q @ np.diag(np.linspace(-2.0, 5.0, 10)) @ q.T)
    stopped = solve_cg(lambda v: h @ v, torch.as_tensor(rng.normal(size=10)), damping=0.01)
    assert stopped.min_eigenvalue is not None and stopped.min_eigenvalue < 0
    assert stopped.residual > TRUSTED_RESIDUAL
    (warning,) = solve_warnings(stopped)
    assert "negative curvature" in warning and "--curvature gauss-newton" in warning
    fine = Solution(torch.zeros(3), "cg", 0.1, residual=1e-4, iterations=3)
    assert solve_warnings(fine) == []
