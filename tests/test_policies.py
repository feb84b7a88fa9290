"""Policies, policy derivation, saving/loading and the limiting filter."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import make_sets
from torch import nn

from demoscrub.errors import DemoscrubError
from demoscrub.influence.functional import FlatPolicy
from demoscrub.pipeline import fit_policy
from demoscrub.policies.derivation import _newton_polish, _Objective, as_tensor, derive_policy
from demoscrub.policies.io import TrainedPolicy, load_policy, save_policy
from demoscrub.policies.limiting_filter import (
    LimitingFilter,
    nao_paper_filter,
    read_limiting_filter,
)
from demoscrub.policies.models import JointConv, make_policy, n_parameters
from demoscrub.policies.nao_imitation import normalise_keypoints


def test_joint_conv_equals_a_zero_padded_conv1d():
    conv = JointConv(joints=6, in_channels=3, out_channels=5)
    reference = torch.nn.Conv1d(3, 5, 3, padding=1, dtype=torch.float64)
    with torch.no_grad():
        reference.weight.copy_(conv.weight.permute(2, 1, 0))
        reference.bias.copy_(conv.bias)
    x = torch.randn(7, 6 * 3, dtype=torch.float64)
    expected = reference(x.reshape(7, 6, 3).transpose(1, 2)).transpose(1, 2).reshape(7, -1)
    torch.testing.assert_close(conv(x), expected, rtol=1e-12, atol=1e-12)


def test_sizes_keep_exact_influence_cheap():
    assert n_parameters(make_policy("mlp", 12, 8)) == 1736
    assert n_parameters(make_policy("convnet", 12, 8)) <= 20_000


def test_linear_policy_is_the_least_squares_solution():
    train, _, _ = make_sets(n_train=100, d=3, k=2, bad_frac=0.0)
    policy, report = fit_policy(train, "linear")
    x = np.hstack([train.states, np.ones((len(train), 1))])
    coef, *_ = np.linalg.lstsq(x, train.actions, rcond=None)
    np.testing.assert_allclose(policy.predict(train.states), x @ coef, atol=1e-10)
    assert report.grad_norm < 1e-10 and report.converged


def test_training_reaches_a_minimum_and_is_deterministic():
    train, _, _ = make_sets(n_train=150, d=4, k=2, seed=4)
    a, report = fit_policy(train, "mlp", hidden=(8,), seed=7)
    b, _ = fit_policy(train, "mlp", hidden=(8,), seed=7)
    c, _ = fit_policy(train, "mlp", hidden=(8,), seed=8)
    assert report.grad_norm < 1e-5 and report.converged
    np.testing.assert_array_equal(a.predict(train.states), b.predict(train.states))
    assert not np.array_equal(a.predict(train.states), c.predict(train.states))


def test_the_newton_polish_only_ever_lowers_the_gradient_norm():
    train, _, _ = make_sets(n_train=150, seed=8)
    plain, plain_report = fit_policy(train, "mlp", hidden=(8,), max_iter=40, polish=False)
    polished, report = fit_policy(train, "mlp", hidden=(8,), max_iter=40)
    # Same L-BFGS start and budget; the polish adds Newton steps, each taken only if it helps.
    assert plain_report.iterations < report.iterations
    assert report.grad_norm < 0.75 * plain_report.grad_norm
    assert report.train_loss <= plain_report.train_loss


def test_the_polish_reaches_one_minimum_whatever_the_precision_and_batches_of_its_products():
    # A Newton step is taken only if it lowers the float64 objective: float32 Hessian products
    # change the steps, not the minimum they lead to, and batches only the order of a sum.
    train, _, _ = make_sets(n_train=150, seed=8)
    s, a = as_tensor(train.states), as_tensor(train.actions)
    found = []
    f32, f64 = torch.float32, torch.float64
    for precision, batch_size in ((f64, None), (f64, 75), (f32, None)):
        module = make_policy("mlp", train.state_dim, train.action_dim, seed=0, hidden=(8,))
        derive_policy(module, s, a, l2=1e-4, max_iter=300, polish=False)
        flat = FlatPolicy(module, l2=1e-4)
        objective = _Objective(flat, 0.0)
        _newton_polish(
            objective, s, a, 1e-9, True, steps=8, precision=precision, batch_size=batch_size
        )
        theta = flat.theta()
        assert objective.value_and_grad(theta, s, a)[1].norm() <= 1e-9
        found.append(theta)
    for theta in found[1:]:
        torch.testing.assert_close(theta, found[0], rtol=0, atol=1e-6)


def test_float32_lbfgs_reaches_the_float64_minimum_to_float32_precision():
    # With a strong proximal term the objective has one minimum: both precisions must find it,
    # and the policy comes back in float64 whatever precision the iterations ran in.
    train, _, _ = make_sets(n_train=150, seed=9)
    found = {}
    for precision in (torch.float64, torch.float32):
        module = make_policy("mlp", train.state_dim, train.action_dim, seed=0, hidden=(8,))
        report = derive_policy(
            module, train.states, train.actions, l2=1e-4, proximal=1.0, max_iter=500,
            polish=False, precision=precision,
        )
        assert all(p.dtype == torch.float64 for p in module.parameters())
        found[precision] = (FlatPolicy(module).theta(), report.train_loss)
    theta64, loss64 = found[torch.float64]
    theta32, loss32 = found[torch.float32]
    torch.testing.assert_close(theta32, theta64, rtol=0, atol=1e-4)
    assert abs(loss32 - loss64) <= 1e-5 * loss64


def test_lbfgs_runs_exactly_the_iterations_it_is_given():
    # Not rounded up to the optimiser's 50-iteration calls: refits warm started for a few
    # iterations depend on it.
    train, _, _ = make_sets(n_train=150, seed=8)
    for max_iter in (7, 60):
        _, report = fit_policy(train, "mlp", hidden=(8,), max_iter=max_iter, polish=False)
        assert report.iterations == max_iter


def test_proximal_term_pulls_the_minimum_towards_the_start_as_the_closed_form_says():
    rng = np.random.default_rng(0)
    states = rng.normal(size=(60, 3))
    actions = states @ rng.normal(size=(3, 2)) + 0.3 * rng.normal(size=(60, 2))
    l2, proximal = 1e-2, 0.5
    module = torch.nn.Linear(3, 2, dtype=torch.float64)  # no standardisation: plain L-BFGS
    start = np.c_[module.weight.detach().numpy(), module.bias.detach().numpy()]
    report = derive_policy(module, states, actions, l2=l2, proximal=proximal)
    # Zero gradient of mean_nj (x_n w_j - a_nj)^2 + l2/2 |w|^2 + proximal/2 |w - w_start|^2.
    x = np.c_[states, np.ones(len(states))]
    c = 2 / actions.size
    expected = np.linalg.solve(c * x.T @ x + (l2 + proximal) * np.eye(4),
                               c * x.T @ actions + proximal * start.T).T
    found = np.c_[module.weight.detach().numpy(), module.bias.detach().numpy()]
    # L-BFGS stops at a gradient norm of 1e-7: the parameters are that close, not closer.
    np.testing.assert_allclose(found, expected, atol=1e-6)
    assert report.converged and report.l2 == l2


def test_linear_policy_solves_the_proximal_objective_in_closed_form():
    train, _, _ = make_sets(n_train=100, d=3, k=2, bad_frac=0.0)
    policy = make_policy("linear", 3, 2, seed=0)
    start = torch.cat([p.detach().reshape(-1) for p in policy.parameters()])
    report = derive_policy(policy, train.states, train.actions, l2=1e-3, proximal=0.5)
    # The reported gradient is that of the whole objective, the proximal term included.
    assert report.iterations == 1 and report.grad_norm < 1e-10
    pinned = make_policy("linear", 3, 2, seed=0)
    derive_policy(pinned, train.states, train.actions, proximal=1e8)
    after = torch.cat([p.detach().reshape(-1) for p in pinned.parameters()])
    torch.testing.assert_close(after, start, atol=1e-6, rtol=0)


def test_inputs_are_standardised_inside_so_pixel_scale_does_not_matter():
    train, _, _ = make_sets(n_train=150, d=4, k=2, seed=4)
    pixels = train.subset(np.arange(len(train)))
    pixels.states = train.states * 300.0 + 320.0
    a, _ = fit_policy(train, "mlp", hidden=(8,), seed=1)
    b, _ = fit_policy(pixels, "mlp", hidden=(8,), seed=1)
    np.testing.assert_allclose(a.predict(train.states), b.predict(pixels.states), atol=1e-3)


def test_save_and_load_round_trip(tmp_path):
    train, _, _ = make_sets(n_train=60, d=4, k=3)
    limits = LimitingFilter(np.full(3, -0.2), np.full(3, 0.3), ["action.0", "action.1", "action.2"])
    policy, _ = fit_policy(train, "convnet", coords=2, max_iter=30, limiting_filter=limits)
    save_policy(policy, tmp_path / "p.pt")
    loaded = load_policy(tmp_path / "p.pt")
    assert isinstance(loaded, TrainedPolicy)
    np.testing.assert_array_equal(loaded.predict(train.states), policy.predict(train.states))
    assert loaded.predict(train.states).max() <= 0.3
    (tmp_path / "junk.pt").write_bytes(b"not a policy")
    with pytest.raises(DemoscrubError, match="not a demoscrub policy"):
        load_policy(tmp_path / "junk.pt")


def test_limiting_filter_from_files(tmp_path):
    (tmp_path / "f.json").write_text(json.dumps({"a": [-1, 1], "b": [0, 2]}))
    (tmp_path / "f.csv").write_text("name,low,high\na,-1,1\nb,0,2\n")
    for path in ("f.json", "f.csv"):
        limits = read_limiting_filter(tmp_path / path)
        np.testing.assert_array_equal(limits(np.array([[-5.0, 5.0]])), [[-1.0, 2.0]])
    (tmp_path / "bad.json").write_text(json.dumps({"a": [2, 1]}))
    with pytest.raises(DemoscrubError, match="low > high"):
        read_limiting_filter(tmp_path / "bad.json")
    reordered = read_limiting_filter(tmp_path / "f.json").aligned(
        ["action.b", "action.c", "action.a"]
    )
    np.testing.assert_array_equal(reordered(np.array([[9.0, 9.0, 9.0]])), [[2.0, 9.0, 1.0]])


def test_paper_filter_is_table_ii():
    limits = nao_paper_filter()
    assert limits.names[1] == "LShoulderRoll"
    np.testing.assert_allclose([limits.low[1], limits.high[1]], [0.0, 1.6580])
    np.testing.assert_allclose([limits.low[7], limits.high[7]], [0.0, 1.5707])


def test_keypoint_normalisation_ignores_camera_shift_scale_and_roll():
    rng = np.random.default_rng(0)
    states = torch.as_tensor(rng.uniform(100, 500, size=(10, 12)))
    angle = 0.3
    rotation = torch.tensor([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    moved = states.reshape(10, 6, 2) @ rotation.T.double() * 1.7 + torch.tensor([40.0, -25.0])
    moved = moved.reshape(10, 12)
    torch.testing.assert_close(normalise_keypoints(moved), normalise_keypoints(states))
    normalised = normalise_keypoints(states).reshape(10, 6, 2)
    torch.testing.assert_close(normalised[:, 0], torch.tensor([[0.5, 0.0]]).double().expand(10, 2))


def test_a_fresh_model_is_of_the_same_kind_and_owes_nothing_to_the_modules_weights():
    from demoscrub.policies.fit import fresh_model

    train, _, _ = make_sets(n_train=120, seed=9)
    anchor, _, _ = make_sets(n_train=60, seed=10)
    one, _ = fit_policy(train, "convnet", seed=1, max_iter=50, polish=False)
    two, _ = fit_policy(train.subset(np.arange(60)), "convnet", seed=2, max_iter=20, polish=False)
    a = fresh_model(one.module, anchor.states, anchor.actions, l2=1e-4, seed=0, max_iter=30)
    b = fresh_model(two.module, anchor.states, anchor.actions, l2=1e-4, seed=0, max_iter=30)
    assert type(a) is type(one.module) and a.config() == one.module.config()
    states = torch.as_tensor(anchor.states)
    torch.testing.assert_close(a(states), b(states), rtol=0, atol=0)
    # Its normalisation is the anchor's own, not the module's.
    torch.testing.assert_close(a.state_norm.mean, torch.as_tensor(anchor.states).mean(0))
    assert fresh_model(nn.Linear(3, 2), anchor.states, anchor.actions, l2=0.0, seed=0) is None
