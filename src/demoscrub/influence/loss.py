"""Per-demonstration losses L(z, theta) = f_loss(pi_theta(s), a)."""

from __future__ import annotations

from collections.abc import Callable

import torch

LossFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def mse(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the action dimensions, one value per demonstration."""
    return ((predicted - target) ** 2).mean(-1)

