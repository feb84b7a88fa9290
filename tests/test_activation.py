"""The logistic tanh: the same function and derivatives as torch.tanh in every autograd mode, and
training that skips the fixed features reaches what training through them reaches."""

from __future__ import annotations

import copy

import numpy as np
import torch
from conftest import make_sets
from torch import nn
from torch.func import hessian, jacfwd, jacrev, jvp, linearize, vmap

from demoscrub.policies.activation import Tanh, tanh
from demoscrub.policies.derivation import as_tensor, derive_policy, fixed_features
from demoscrub.policies.models import MLPPolicy, make_policy

X = torch.linspace(-12, 12, 601, dtype=torch.float64).reshape(-1, 1) * torch.tensor(
    [1.0, 0.37, 0.01], dtype=torch.float64)


def cubed_sum(activation):
    return lambda x: (activation(x) ** 3).sum()


def test_values_match_torch_tanh_to_a_few_units_in_the_last_place():
    got, want = tanh(X), torch.tanh(X)
    assert (got - want).abs().max() <= 4 * torch.finfo(torch.float64).eps
    assert tanh(torch.tensor([0.0], dtype=torch.float64)).item() == 0.0
    assert tanh(torch.tensor([-40.0, 40.0])).tolist() == [-1.0, 1.0]  # saturates, no NaN


def test_every_autograd_mode_gives_torch_tanh_derivatives():
    ours, theirs = cubed_sum(tanh), cubed_sum(torch.tanh)
    small = X[::60]
    tangent = torch.cos(7 * X)
    close = dict(rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(torch.func.grad(ours)(X), torch.func.grad(theirs)(X), **close)
    torch.testing.assert_close(hessian(ours)(small), hessian(theirs)(small), **close)
    torch.testing.assert_close(jacfwd(jacrev(ours))(small), jacfwd(jacrev(theirs))(small),
                               **close)
    torch.testing.assert_close(jvp(tanh, (X,), (tangent,))[1],
                               jvp(torch.tanh, (X,), (tangent,))[1], **close)
    tangents = torch.stack([tangent, -2 * tangent])
    torch.testing.assert_close(vmap(lambda t: jvp(tanh, (X,), (t,))[1])(tangents),
                               vmap(lambda t: jvp(torch.tanh, (X,), (t,))[1])(tangents), **close)
    torch.testing.assert_close(linearize(tanh, X)[1](tangent),
                               linearize(torch.tanh, X)[1](tangent), **close)
    # Double backward, as the Hessian-vector products run it.
    products = []
    for f in (ours, theirs):
        x = X.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(f(x), x, create_graph=True)
        products.append(torch.autograd.grad(g, x, tangent)[0])
    torch.testing.assert_close(products[0], products[1], **close)
    assert torch.autograd.gradgradcheck(tanh, (small.clone().requires_grad_(True),))


def test_the_policies_use_it_and_predict_as_with_torch_tanh():
    policy = make_policy("convnet", 12, 8, seed=3)
    assert any(isinstance(m, Tanh) for m in policy.modules())
    assert not any(isinstance(m, nn.Tanh) for m in policy.modules())
    reference = copy.deepcopy(policy)
    for module in reference.modules():
        for name, child in module.named_children():
            if isinstance(child, Tanh):
                setattr(module, name, nn.Tanh())
    states = torch.randn(50, 12, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(policy(states), reference(states), rtol=0, atol=1e-14)


def test_training_on_the_fixed_features_follows_the_same_path_as_through_them():
    train, _, _ = make_sets(n_train=80, seed=4)
    s, a = as_tensor(train.states), as_tensor(train.actions)
    policy = make_policy("mlp", s.shape[1], a.shape[1], seed=2)
    policy.fit_normalisation(s, a)
    inputs, predict = fixed_features(policy, s)
    assert inputs is not s and torch.equal(predict(inputs), policy(s))

    class Plain(nn.Module):  # the same policy, its features recomputed at every step
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, states):
            return self.inner(states)

    plain = Plain(copy.deepcopy(policy))
    assert fixed_features(plain, s)[0] is s
    for module in (policy, plain):
        derive_policy(module, s, a, l2=1e-3, max_iter=40, fit_normalisation=False, polish=False)
    np.testing.assert_allclose(
        torch.cat([p.detach().flatten() for p in policy.parameters()]).numpy(),
        torch.cat([p.detach().flatten() for p in plain.parameters()]).numpy(),
        rtol=0, atol=1e-12,
    )


class LearnedFeatures(MLPPolicy):
    """An MLP whose features hold a trainable gain: nothing about them is fixed."""

    def __init__(self, state_dim: int, action_dim: int) -> None:
        super().__init__(state_dim, action_dim)
        self.gain = nn.Parameter(torch.ones((), dtype=torch.float64))

    def features(self, states):
        return super().features(states) * self.gain


def test_features_with_a_trainable_part_are_recomputed_and_trained():
    train, _, _ = make_sets(n_train=60, seed=5)
    s, a = as_tensor(train.states), as_tensor(train.actions)
    torch.manual_seed(0)
    policy = LearnedFeatures(s.shape[1], a.shape[1])
    policy.fit_normalisation(s, a)
    inputs, predict = fixed_features(policy, s)
    assert inputs is s and predict is policy  # a trainable parameter: not computed once
    derive_policy(policy, s, a, l2=0.0, max_iter=30, fit_normalisation=False, polish=False)
    assert abs(float(policy.gain.detach()) - 1.0) > 1e-6
