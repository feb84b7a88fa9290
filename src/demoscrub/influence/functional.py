"""A policy as a pure function of one flat parameter vector theta (torch.func.functional_call)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.func import functional_call

from demoscrub.influence.loss import LossFn, mse


@dataclass
class FlatPolicy:
    """Views a module's trainable parameters as one vector theta of length K.

    ``losses(theta, states, actions)`` is the per-demonstration loss vector; ``objective`` adds the
    ridge penalty (l2 / 2) * ||theta||^2 to the mean training loss (eq. 1-2).
    """

    module: nn.Module
    loss_fn: LossFn = mse
    l2: float = 0.0

    def __post_init__(self) -> None:
        named = [(n, p) for n, p in self.module.named_parameters() if p.requires_grad]
        self.names = [n for n, _ in named]
        self.shapes = [p.shape for _, p in named]
        self.numels = [p.numel() for _, p in named]
        self.frozen = {
            n: p.detach() for n, p in self.module.named_parameters() if not p.requires_grad
        }
        self.buffers = dict(self.module.named_buffers())

    @property
    def n_params(self) -> int:
        return sum(self.numels)

    def theta(self) -> torch.Tensor:
        """The module's current parameters as one detached vector."""
        return torch.cat(
            [p.detach().reshape(-1) for p in self.module.parameters() if p.requires_grad]
        )

    def load(self, theta: torch.Tensor) -> None:
        """Write ``theta`` back into the module."""
        with torch.no_grad():
            for p, value in zip(
                (p for p in self.module.parameters() if p.requires_grad),
                theta.split(self.numels),
                strict=True,
            ):
                p.copy_(value.view_as(p))

    def unflatten(self, theta: torch.Tensor) -> dict[str, torch.Tensor]:
        chunks = theta.split(self.numels)
        params = {n: c.view(s) for n, c, s in zip(self.names, chunks, self.shapes, strict=True)}
        return {**params, **self.frozen, **self.buffers}

    def predict(self, theta: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        return functional_call(self.module, self.unflatten(theta), (states,))

    def losses(
        self, theta: torch.Tensor, states: torch.Tensor, actions: torch.Tensor
    ) -> torch.Tensor:
        return self.loss_fn(self.predict(theta, states), actions)

    def penalty(self, theta: torch.Tensor) -> torch.Tensor:
        return 0.5 * self.l2 * theta.dot(theta)

    def objective(
        self, theta: torch.Tensor, states: torch.Tensor, actions: torch.Tensor
    ) -> torch.Tensor:
        """Training objective: mean loss over the given demonstrations plus the ridge penalty."""
        return self.losses(theta, states, actions).mean() + self.penalty(theta)
