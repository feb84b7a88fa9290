"""Influence (eq. 11) against closed forms, explicit gradients and leave-one-out retraining."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import make_sets

from demoscrub.experiments.leave_one_out import leave_one_out_changes
from demoscrub.influence.curvature import Curvature
from demoscrub.influence.functional import FlatPolicy
from demoscrub.influence.scores import directional_losses, mean_gradient, solve
from demoscrub.pipeline import compute_influence, fit_policy


def linear_closed_form(policy, train, ref, l2):
    """I_n for the linear policy from the analytic gradients and Hessian of least squares."""
    mean, scale = policy.state_norm.mean.numpy(), policy.state_norm.scale.numpy()
    a_mean, a_scale = policy.action_norm.mean.numpy(), policy.action_norm.scale.numpy()
    w = policy.core.weight.detach().numpy()
    b = policy.core.bias.detach().numpy()
    k = train.action_dim

    def features(states):
        return np.hstack([(states - mean) / scale, np.ones((len(states), 1))])

    def per_demo_grads(states, actions):
        phi = features(states)
        resid = a_scale * (phi @ np.hstack([w, b[:, None]]).T) + a_mean - actions  # [n, k]
        # theta = (W row-major, then b): d/dW_jc = 2/k s_j e_j x_c, d/db_j = 2/k s_j e_j.
        gw = (2 / k) * (a_scale * resid)[:, :, None] * phi[:, None, :-1]
        gb = (2 / k) * a_scale * resid
        return np.hstack([gw.reshape(len(states), -1), gb])

    phi = features(train.states)
    gram = phi.T @ phi / len(phi)
    blocks = [(2 / k) * a_scale[j] ** 2 * gram for j in range(k)]
    d = phi.shape[1] - 1
    hess = np.zeros((k * (d + 1), k * (d + 1)))
    # Parameter order: W[j, c] at j*d + c, b[j] at k*d + j.
    for j in range(k):
        idx = np.r_[j * d : (j + 1) * d, k * d + j]
        hess[np.ix_(idx, idx)] = blocks[j]
    hess += l2 * np.eye(len(hess))
    g_ref = per_demo_grads(ref.states, ref.actions).mean(0)
    g_train = per_demo_grads(train.states, train.actions)
    return g_train @ np.linalg.solve(hess, g_ref) / len(train)


@pytest.mark.parametrize("l2", [0.0, 0.05])
def test_linear_influence_matches_closed_form(small_sets, l2):
    train, ref, _ = small_sets
    policy, _ = fit_policy(train, "linear", l2=l2)
    result = compute_influence(policy, train, ref, solver="direct", damping=0.0)
    expected = linear_closed_form(policy.module, train, ref, l2)
    np.testing.assert_allclose(result.influence, expected, rtol=1e-7, atol=1e-12)


def test_linear_influence_matches_leave_one_out(small_sets):
    train, ref, _ = small_sets
    policy, _ = fit_policy(train, "linear")
    result = compute_influence(policy, train, ref, solver="direct", damping=0.0)
    rows = np.arange(len(train))
    actual = leave_one_out_changes(policy, train, ref, rows, 0.0)
    assert np.corrcoef(result.influence, actual)[0, 1] >= 0.99


@pytest.mark.parametrize(("name", "config"), [("mlp", {"hidden": (16,)}), ("convnet", {})])
def test_network_influence_predicts_leave_one_out(name, config):
    """Koh & Liang's validation: 30 retrainings incl. the most negative and most positive.

    Reached: Pearson 0.97 (mlp) and 0.96 (convnet). What limits it: removing a misleading
    demonstration of a 120-demonstration set moves the minimum far enough that the quadratic model
    of the loss is off, and the convnet's near-flat directions (a few tiny negative eigenvalues).
    With l2 = 1e-3 instead of 1e-2 the same check gives 0.85 and 0.66.
    """
    train, ref, _ = make_sets(n_train=120, n_ref=60, d=6, k=2, seed=3)
    l2 = 1e-2
    policy, report = fit_policy(train, name, l2=l2, seed=1, max_iter=3000, **config)
    assert report.grad_norm < 1e-6
    result = compute_influence(policy, train, ref, solver="direct")
    order = np.argsort(result.influence)
    extremes = np.r_[order[:10], order[-10:]]
    others = np.random.default_rng(0).choice(np.setdiff1d(order, extremes), 10, replace=False)
    rows = np.r_[extremes, others]
    actual = leave_one_out_changes(policy, train, ref, rows, l2, grad_tol=1e-10, max_iter=500)
    pearson = np.corrcoef(result.influence[rows], actual)[0, 1]
    assert pearson >= 0.9, pearson


def test_jvp_equals_explicit_per_sample_gradients(small_sets):
    train, ref, _ = small_sets
    policy, _ = fit_policy(train, "mlp", hidden=(8,), max_iter=50)
    flat = FlatPolicy(policy.module, l2=1e-4)
    theta = flat.theta()
    s, a = torch.as_tensor(train.states), torch.as_tensor(train.actions)
    generator = torch.Generator().manual_seed(0)
    direction = torch.randn(flat.n_params, dtype=torch.float64, generator=generator)
    jvp_values = directional_losses(flat, theta, direction, s, a, batch_size=37)
    explicit = []
    for i in range(len(s)):
        t = theta.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(flat.losses(t, s[i : i + 1], a[i : i + 1]).sum(), t)
        explicit.append(float(g @ direction))
    np.testing.assert_allclose(jvp_values.numpy(), explicit, rtol=0, atol=1e-10)


def test_solvers_agree(small_sets):
    train, ref, _ = small_sets
    policy, _ = fit_policy(train, "mlp", hidden=(8,))
    flat = FlatPolicy(policy.module, l2=1e-3)
    theta = flat.theta()
    s, a = torch.as_tensor(train.states), torch.as_tensor(train.actions)
    b = mean_gradient(flat, theta, torch.as_tensor(ref.states), torch.as_tensor(ref.actions))
    op = Curvature(flat, theta, s, a, "gauss-newton")
    damping = 1e-2
    x = {name: solve(op, b, name, damping=damping).x for name in ("direct", "cg", "lissa")}
    np.testing.assert_allclose(x["cg"], x["direct"], rtol=1e-6, atol=1e-9 * x["direct"].norm())
    assert (x["lissa"] - x["direct"]).norm() / x["direct"].norm() < 1e-3


def test_gauss_newton_is_psd_and_hessian_matches_finite_differences(small_sets):
    train, _, _ = small_sets
    policy, _ = fit_policy(train, "mlp", hidden=(6,), max_iter=30)
    flat = FlatPolicy(policy.module, l2=0.0)
    theta = flat.theta()
    s, a = torch.as_tensor(train.states), torch.as_tensor(train.actions)
    gn = Curvature(flat, theta, s, a, "gauss-newton").dense()
    assert torch.linalg.eigvalsh(gn).min() > -1e-10
    hess = Curvature(flat, theta, s, a, "hessian")
    v = torch.randn(flat.n_params, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    eps = 1e-5

    def grad_at(t):
        t = t.clone().requires_grad_(True)
        return torch.autograd.grad(flat.objective(t, s, a), t)[0]

    finite = (grad_at(theta + eps * v) - grad_at(theta - eps * v)) / (2 * eps)
    np.testing.assert_allclose(hess.matvec(v), finite, rtol=1e-5, atol=1e-8)


def test_batched_curvature_equals_full_batch(small_sets):
    train, _, _ = small_sets
    policy, _ = fit_policy(train, "convnet", coords=2, max_iter=20)
    flat = FlatPolicy(policy.module, l2=1e-4)
    theta = flat.theta()
    s, a = torch.as_tensor(train.states), torch.as_tensor(train.actions)
    v = torch.randn(flat.n_params, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    for kind in ("hessian", "gauss-newton"):
        full = Curvature(flat, theta, s, a, kind).matvec(v)
        batched = Curvature(flat, theta, s, a, kind, batch_size=64).matvec(v)
        np.testing.assert_allclose(batched, full, rtol=1e-10, atol=1e-13)


def test_misleading_demonstrations_are_negative():
    train, ref, bad = make_sets(n_train=400, n_ref=150, bad_frac=0.08, seed=5)
    policy, _ = fit_policy(train, "mlp", hidden=(16,))
    result = compute_influence(policy, train, ref)
    from sklearn.metrics import roc_auc_score

    labels = np.zeros(len(train))
    labels[bad] = 1
    assert roc_auc_score(labels, -result.influence) > 0.9
    assert result.negative[bad].mean() > 0.9
    for key in ("curvature", "solver", "damping", "solver_residual", "grad_norm"):
        assert key in result.diagnostics
