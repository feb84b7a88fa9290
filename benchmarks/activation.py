"""What the policies' tanh costs, and what computing it through the logistic function saves.

    .venv/bin/python benchmarks/activation.py [--threads 1] [--repeat 5] [--iterations 200]

Side by side in one run, for each built-in policy on generated key-joint data (10,000 rows for the
small networks, 7,200 for the 103k-parameter MLP, as in the peer benchmark):

1. the activation alone: ``torch.tanh`` against demoscrub's 2 sigmoid(2x) - 1, and ``torch.sigmoid``
   beside them, on a 10,000 x 96 tensor;
2. one training step (forward and backward of the mean loss) in float32, as the derivation and
   the re-fits run it: ``nn.Tanh`` layers and the features recomputed every step ("before"),
   against demoscrub's :class:`~demoscrub.policies.activation.Tanh` with the features computed once
   (:func:`~demoscrub.policies.derivation.fixed_features`, "now");
3. one Hessian-vector product by double backward, float32 and float64, before and now;
4. a derivation of ``--iterations`` float32 L-BFGS iterations from the same start, before and now,
   interleaved twice: the faster seconds of each, and the training loss each reaches.

Times are the best of ``--repeat``; the ratio is now / before. The values of the two activations
are compared too (largest difference over the tensor).
"""

from __future__ import annotations

import argparse
import copy
import os
import time

import numpy as np
import torch
from torch import nn

from demoscrub.experiments.generator import generate_benchmark
from demoscrub.influence.functional import FlatPolicy
from demoscrub.policies.activation import Tanh, tanh
from demoscrub.policies.derivation import as_tensor, derive_policy
from demoscrub.policies.fit import make_policy

POLICIES = (
    ("nao-imitation", {}, 10_000),
    ("mlp", {}, 10_000),
    ("mlp", {"hidden": [256, 256, 128]}, 7_200),
)


class Recomputed(nn.Module):
    """A policy seen as a plain module: its features are recomputed at every call ("before")."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return self.policy(states)


def with_torch_tanh(policy: nn.Module) -> nn.Module:
    """A copy of ``policy`` with every demoscrub Tanh replaced by ``nn.Tanh``."""
    policy = copy.deepcopy(policy)
    for module in policy.modules():
        for name, child in module.named_children():
            if isinstance(child, Tanh):
                setattr(module, name, nn.Tanh())
    return policy


def best_ms(function, repeat: int, inner: int = 10) -> float:
    function()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        for _ in range(inner):
            function()
        times.append((time.perf_counter() - start) / inner)
    return 1e3 * min(times)


def key_joints(n: int) -> tuple[np.ndarray, np.ndarray]:
    bench = generate_benchmark("sessions", small=False, seed=0)
    states, actions = bench.clean.states, bench.clean.actions
    rows = np.arange(n) % len(states)
    return states[rows], actions[rows]


def step(module: nn.Module, s: torch.Tensor, a: torch.Tensor):
    def run() -> None:
        module.zero_grad()
        ((module(s) - a) ** 2).mean().backward()
    return run


def product(module: nn.Module, s: torch.Tensor, a: torch.Tensor, seed: int):
    params = [p for p in module.parameters() if p.requires_grad]
    loss = ((module(s) - a) ** 2).mean()
    grads = torch.autograd.grad(loss, params, create_graph=True)
    generator = torch.Generator().manual_seed(seed)
    vector = [torch.randn(p.shape, generator=generator, dtype=p.dtype) for p in params]

    def run() -> None:
        torch.autograd.grad(grads, params, vector, retain_graph=True)
    return run


def activation_alone(repeat: int) -> None:
    x = torch.randn(10_000, 96, generator=torch.Generator().manual_seed(0))
    torch_ms = best_ms(lambda: torch.tanh(x), repeat, 50)
    ours_ms = best_ms(lambda: tanh(x), repeat, 50)
    sigmoid_ms = best_ms(lambda: torch.sigmoid(x), repeat, 50)
    gap = float((tanh(x.double()) - torch.tanh(x.double())).abs().max())
    print(f"activation, 10,000 x 96 float32: torch.tanh {torch_ms:.3f} ms, 2 sigmoid(2x) - 1 "
          f"{ours_ms:.3f} ms ({ours_ms / torch_ms:.2f}x), torch.sigmoid {sigmoid_ms:.3f} ms; "
          f"largest difference in float64 {gap:.1e}\n")


def compare(name: str, config: dict, n: int, repeat: int, iterations: int) -> list[str]:
    states, actions = key_joints(n)
    now = make_policy(name, states.shape[1], actions.shape[1], seed=0, **config)
    s64, a64 = as_tensor(states), as_tensor(actions)
    now.fit_normalisation(s64, a64)
    before = Recomputed(with_torch_tanh(now))
    rows = []
    label = f"{name} {config.get('hidden', '')}".strip()
    k = FlatPolicy(now).n_params
    s32, a32 = s64.float(), a64.float()
    now32, before32 = copy.deepcopy(now).float(), copy.deepcopy(before).float()
    features32 = now32.features(s32)
    timings = {
        "training step, float32": (
            best_ms(step(before32, s32, a32), repeat),
            best_ms(lambda: (now32.zero_grad(), ((now32.head(features32) - a32) ** 2)
                             .mean().backward()), repeat),
        ),
    }
    for dtype, b, c, s, a in (("float32", before32, now32, s32, a32),
                              ("float64", before, now, s64, a64)):
        timings[f"Hessian-vector product, {dtype}"] = (
            best_ms(product(b, s, a, 0), repeat), best_ms(product(c, s, a, 0), repeat))
    for what, (old, new) in timings.items():
        rows.append(f"| {label} | {k:,} | {what} | {old:.2f} ms | {new:.2f} ms | "
                    f"{new / old:.2f}x |")
    derived: dict[str, tuple[float, float]] = {}
    for _ in range(2):  # interleaved, best of two: neither side pays the warm-up alone
        for key, module in (("before", before), ("now", now)):
            module = copy.deepcopy(module)
            start = time.perf_counter()
            report = derive_policy(module, s64, a64, l2=1e-4, max_iter=iterations,
                                   fit_normalisation=False, polish=False,
                                   precision=torch.float32)
            seconds = time.perf_counter() - start
            if key not in derived or seconds < derived[key][0]:
                derived[key] = (seconds, report.train_loss)
    (old, old_loss), (new, new_loss) = derived["before"], derived["now"]
    rows.append(f"| {label} | {k:,} | {iterations} L-BFGS iterations, float32 | {old:.2f} s "
                f"(loss {old_loss:.5g}) | {new:.2f} s (loss {new_loss:.5g}) | {new / old:.2f}x |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--iterations", type=int, default=200)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"{os.cpu_count()} CPUs, torch {torch.__version__}, {args.threads} thread(s), "
          f"CPU capability {torch.backends.cpu.get_cpu_capability()}, load average "
          + "/".join(f"{x:.1f}" for x in os.getloadavg()) + "\n")
    activation_alone(args.repeat)
    print("| policy | parameters | what | before: nn.Tanh, features every step | now | ratio |")
    print("|---|---|---|---|---|---|")
    for name, config, n in POLICIES:
        for row in compare(name, config, n, args.repeat, args.iterations):
            print(row, flush=True)
    print("\nload average after: " + "/".join(f"{x:.1f}" for x in os.getloadavg()))


if __name__ == "__main__":
    main()
