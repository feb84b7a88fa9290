"""tanh through the logistic function: the same activation, several times cheaper on a CPU.

tanh(x) = 2 sigmoid(2x) - 1. PyTorch's CPU tanh kernel is about ten times slower than its sigmoid
(float32, 10,000 x 96 values: 0.99 ms against 0.10 ms on the 2-core development machine;
``benchmarks/activation.py``), and the policies' tanh layers were the largest single cost of a
training step after the matrix products. :class:`Tanh` computes the identity above and gives its
derivative from the output, 1 - y^2, as ``torch.tanh`` does, so backward, double backward (the
Hessian-vector products) and forward mode (the JVP of the losses, ``torch.func``) all see the
exact derivative of what the forward pass returned. Values agree with ``torch.tanh`` to a few
units in the last place near zero and better elsewhere.
"""

from __future__ import annotations

import torch
from torch import nn


class _LogisticTanh(torch.autograd.Function):
    generate_vmap_rule = True

    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        return 2 * torch.sigmoid(2 * x) - 1

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.save_for_backward(output)
        ctx.save_for_forward(output)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)

    @staticmethod
    def jvp(ctx, tangent: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(tangent, y)


def tanh(x: torch.Tensor) -> torch.Tensor:
    """tanh(x), computed as 2 sigmoid(2x) - 1, with every autograd mode."""
    return _LogisticTanh.apply(x)


class Tanh(nn.Module):
    """``nn.Tanh`` computed as 2 sigmoid(2x) - 1 (module docstring)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return tanh(x)
