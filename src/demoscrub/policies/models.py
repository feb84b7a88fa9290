"""Policy models pi_theta: states -> actions, each standardising its inputs and outputs inside.

Standardisation lives in buffers (not parameters), so raw pixel coordinates work and the
influence computation sees only the learned weights. Activations are smooth (tanh, computed as
2 sigmoid(2x) - 1: :mod:`demoscrub.policies.activation`) so that the Hessian of the training loss
is informative.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from demoscrub.policies.activation import Tanh


class Standardize(nn.Module):
    """Affine map with fixed buffers: (x - mean) / scale, or its inverse."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("scale", torch.ones(dim, dtype=torch.float64))

    def fit(self, values: torch.Tensor) -> Standardize:
        self.mean = values.mean(0).to(self.mean)
        scale = values.std(0) if len(values) > 1 else torch.ones_like(self.scale)
        # A constant column keeps scale 1 instead of dividing by zero.
        self.scale = torch.where(scale > 1e-12, scale, torch.ones_like(scale)).to(self.scale)
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.scale

    def inverse(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.scale + self.mean


class Policy(nn.Module):
    """A core network between an input standardiser and an output de-standardiser.

    Subclasses set ``self.core``; ``forward`` maps raw states to raw actions.
    """

    name = "policy"

    def __init__(self, state_dim: int, action_dim: int) -> None:
        super().__init__()
        self.state_dim = state_dim
        self.action_dim = action_dim
        self.state_norm = Standardize(state_dim)
        self.action_norm = Standardize(action_dim)

    def fit_normalisation(self, states: torch.Tensor, actions: torch.Tensor) -> None:
        self.state_norm.fit(states)
        self.action_norm.fit(actions)

    def features(self, states: torch.Tensor) -> torch.Tensor:
        """The core's input: standardised states (subclasses may add domain features)."""
        return self.state_norm(states)

    def head(self, features: torch.Tensor) -> torch.Tensor:
        """Raw actions from the core's input (what ``forward`` does after :meth:`features`)."""
        return self.action_norm.inverse(self.core(features))

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(states))

    def config(self) -> dict:
        """Constructor arguments, so a saved policy can be rebuilt."""
        return {"state_dim": self.state_dim, "action_dim": self.action_dim}


class LinearPolicy(Policy):
    """Affine policy a = W s + b (ordinary or ridge least squares)."""

    name = "linear"

    def __init__(self, state_dim: int, action_dim: int) -> None:
        super().__init__(state_dim, action_dim)
        self.core = nn.Linear(state_dim, action_dim, dtype=torch.float64)


class MLPPolicy(Policy):
    """Fully connected tanh network; the default (32, 32) has about 1.7k parameters for 12 -> 8."""

    name = "mlp"

    def __init__(self, state_dim: int, action_dim: int, hidden: tuple[int, ...] = (32, 32)) -> None:
        super().__init__(state_dim, action_dim)
        self.hidden = tuple(int(h) for h in hidden)
        layers: list[nn.Module] = []
        width = state_dim
        for h in self.hidden:
            layers += [nn.Linear(width, h, dtype=torch.float64), Tanh()]
            width = h
        layers.append(nn.Linear(width, action_dim, dtype=torch.float64))
        self.core = nn.Sequential(*layers)

    def config(self) -> dict:
        return {**super().config(), "hidden": list(self.hidden)}


class ConvNetPolicy(Policy):
    """A small 1-D ConvNet over the ordered key joints.

    The state is read as a sequence of joints, ``coords`` numbers each (x, y for 2-D key joints), so
    the convolutions share weights across neighbouring joints in the given order (shoulders, elbows,
    wrists). Two convolutions, then two dense layers: about 2.1k parameters for 6 joints to 8
    angles.
    """

    name = "convnet"

    def __init__(
        self, state_dim: int, action_dim: int, coords: int = 2, channels: int = 8, hidden: int = 32
    ) -> None:
        super().__init__(state_dim, action_dim)
        if state_dim % coords:
            coords = 1
        self.coords, self.channels, self.hidden = coords, channels, hidden
        self.joints = state_dim // coords
        f64 = torch.float64
        self.core = nn.Sequential(
            JointConv(self.joints, coords, channels),
            Tanh(),
            JointConv(self.joints, channels, channels),
            Tanh(),
            nn.Linear(channels * self.joints, hidden, dtype=f64),
            Tanh(),
            nn.Linear(hidden, action_dim, dtype=f64),
        )

    def config(self) -> dict:
        return {
            **super().config(),
            "coords": self.coords,
            "channels": self.channels,
            "hidden": self.hidden,
        }


class JointConv(nn.Module):
    """1-D convolution along the joint axis, zero padded to keep the length: [B, J*C] -> [B, J*O].

    The same map as ``nn.Conv1d(C, O, kernel_size, padding=kernel_size // 2)`` on [B, C, J], with
    the features stored joint-major. It is applied as one product with the banded block-Toeplitz
    matrix the kernel defines: on a handful of joints that is several times faster on a CPU than
    the convolution kernel, and every autograd mode (the Hessian products, the JVP) handles it.
    """

    def __init__(self, joints: int, in_channels: int, out_channels: int, kernel_size: int = 3):
        super().__init__()
        if kernel_size % 2 == 0:
            raise ValueError("kernel_size must be odd")
        self.joints, self.in_channels, self.out_channels = joints, in_channels, out_channels
        bound = 1.0 / math.sqrt(in_channels * kernel_size)
        f64 = torch.float64
        self.weight = nn.Parameter(
            torch.empty(kernel_size, in_channels, out_channels, dtype=f64).uniform_(-bound, bound)
        )
        self.bias = nn.Parameter(torch.empty(out_channels, dtype=f64).uniform_(-bound, bound))
        offset = torch.arange(joints)[:, None] - torch.arange(joints)[None, :] + kernel_size // 2
        valid = (offset >= 0) & (offset < kernel_size)
        # Index kernel_size selects an appended zero block: joints too far apart do not interact.
        self.register_buffer("band", torch.where(valid, offset, kernel_size), persistent=False)

    def matrix(self) -> torch.Tensor:
        """The [J*C, J*O] matrix of the convolution."""
        zero = torch.zeros_like(self.weight[:1])
        blocks = torch.cat([self.weight, zero])[self.band]  # [J_in, J_out, C, O]
        return blocks.permute(0, 2, 1, 3).reshape(
            self.joints * self.in_channels, self.joints * self.out_channels
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x @ self.matrix() + self.bias.repeat(self.joints)


POLICIES: dict[str, type[Policy]] = {
    cls.name: cls for cls in (LinearPolicy, MLPPolicy, ConvNetPolicy)
}


def make_policy(name: str, state_dim: int, action_dim: int, seed: int = 0, **config) -> Policy:
    """Build a policy by name (``linear``, ``mlp``, ``convnet``, or a registered domain policy),
    its initial weights drawn from ``seed``."""
    from demoscrub.errors import DemoscrubError

    if name not in POLICIES:
        raise DemoscrubError(f"unknown policy {name!r}; expected one of {', '.join(POLICIES)}")
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return POLICIES[name](state_dim, action_dim, **config)


def n_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
