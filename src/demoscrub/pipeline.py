"""The library's front door: derive a policy, score demonstrations, handle them.

train, ref = read_demoset("train.csv"), read_demoset("ref.csv")
policy, report = fit_policy(train, "mlp", seed=0)
result = compute_influence(policy, train, ref)
outcome = clean(train, ref, policy="mlp")          # all three steps, Algorithm 1 at alpha 0.10
improved = train.subset(outcome.handling.kept_rows)
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from demoscrub.data.checks import check_trainable
from demoscrub.data.demoset import DemoSet
from demoscrub.errors import DemoscrubError
from demoscrub.handling import Handling, group_influence, handle, rows_of_groups
from demoscrub.influence.functional import FlatPolicy
from demoscrub.influence.scores import InfluenceResult, influence_scores
from demoscrub.policies.derivation import DerivationReport, derive_policy
from demoscrub.policies.io import TrainedPolicy
from demoscrub.policies.limiting_filter import LimitingFilter, nao_paper_filter
from demoscrub.policies.loss import LossFn, mse
from demoscrub.policies.models import POLICIES, Policy, make_policy
from demoscrub.policies.nao_imitation import NaoImitationPolicy, check_layout

NETWORK_L2 = 1e-4


def default_l2(policy_name: str) -> float:
    """Ridge penalty when none is given: 0 for the linear policy (ordinary least squares), 1e-4 for
    networks, whose Hessian is otherwise often singular at the minimum."""
    return 0.0 if policy_name == "linear" else NETWORK_L2


def fit_policy(
    train: DemoSet,
    policy: str | nn.Module = "mlp",
    *,
    l2: float | None = None,
    seed: int = 0,
    loss_fn: LossFn = mse,
    limiting_filter: LimitingFilter | None = None,
    max_iter: int = 1000,
    polish: bool = True,
    quiet: bool = True,
    **config,
) -> tuple[TrainedPolicy, DerivationReport]:
    """Derive a policy from ``train`` (eq. 1-2): by name (``linear``, ``mlp``, ``convnet``, ...) or
    any module, trained in place. ``polish=False`` skips the Newton steps after L-BFGS.

    Values too large to train on, and a derivation that ends in a non-finite loss, raise a
    :class:`DemoscrubError` rather than give a policy of NaNs.
    """
    check_trainable(train)
    if isinstance(policy, str):
        name = policy
        if name == NaoImitationPolicy.name:
            check_layout(train.state_names, train.action_names, train.source)
            limiting_filter = limiting_filter or nao_paper_filter()
        if name not in POLICIES:
            raise DemoscrubError(f"unknown policy {name!r}; expected one of {', '.join(POLICIES)}")
        module = make_policy(name, train.state_dim, train.action_dim, seed=seed, **config)
    else:
        name, module = getattr(policy, "name", type(policy).__name__), policy
    l2 = default_l2(name) if l2 is None else l2
    report = derive_policy(
        module, train.states, train.actions, l2=l2, loss_fn=loss_fn, max_iter=max_iter,
        polish=polish, quiet=quiet,
    )
    if not np.isfinite(report.train_loss) or not np.isfinite(report.grad_norm):
        raise DemoscrubError(
            f"{train.source}: training ended with loss {report.train_loss:g}; its values are too "
            "large (or too far apart) to train on: rescale them"
        )
    if limiting_filter is not None:
        limiting_filter = limiting_filter.aligned(train.action_names)
    info = {"derivation": report.to_dict(), "seed": seed, "n_train": len(train)}
    return TrainedPolicy(
        module, train.state_names, train.action_names, limiting_filter, info
    ), report


def _device(name: str) -> torch.device:
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise DemoscrubError(f"--device {name}: not a torch device (cpu, cuda, cuda:1)") from exc
    if device.type == "cuda" and not torch.cuda.is_available():
        raise DemoscrubError(f"--device {name}: no CUDA device is available here")
    return device


def _module_of(policy: TrainedPolicy | nn.Module) -> nn.Module:
    return policy.module if isinstance(policy, TrainedPolicy) else policy


def compute_influence(
    policy: TrainedPolicy | nn.Module,
    train: DemoSet,
    reference: DemoSet,
    *,
    l2: float | None = None,
    loss_fn: LossFn = mse,
    curvature: str = "hessian",
    solver: str = "auto",
    damping: float | None = None,
    damping_rel: float | None = None,
    batch_size: int = 8192,
    quiet: bool = True,
    device: str | None = None,
) -> InfluenceResult:
    """Influence I_n of every training demonstration on the mean reference loss (eq. 11).

    ``l2`` must be the ridge penalty the policy was derived with; for a :class:`TrainedPolicy` it is
    read from its derivation report. ``device`` (``cpu``, ``cuda``, ``cuda:1``) runs the
    computation on a copy of the policy there. Inside a torch.distributed process group (under
    ``torchrun``) every process scores its shard of the training set and all get every influence.
    """
    from demoscrub.influence import distributed

    reference = train.check_compatible(reference)
    module = _module_of(policy)
    if l2 is None:
        derivation = policy.info.get("derivation", {}) if isinstance(policy, TrainedPolicy) else {}
        l2 = derivation.get("l2", 0.0)
    if device is not None:
        module = copy.deepcopy(module).to(_device(device))
    flat = FlatPolicy(module, loss_fn, l2)
    options = {} if damping_rel is None else {"damping_rel": damping_rel}
    as_t = torch.as_tensor
    score = distributed.sharded_influence if distributed.world()[1] > 1 else influence_scores
    return score(
        flat,
        flat.theta(),
        as_t(train.states),
        as_t(train.actions),
        as_t(reference.states),
        as_t(reference.actions),
        curvature=curvature,
        solver=solver,
        damping=damping,
        batch_size=batch_size,
        quiet=quiet,
        **options,
    )


@dataclass
class CleanResult:
    """Scores, the handling decision (per row, or per group when grouped), and the improved set."""

    policy: TrainedPolicy
    derivation: DerivationReport | None
    result: InfluenceResult
    handling: Handling
    kept_rows: np.ndarray
    group_labels: np.ndarray | None = None
    group_scores: np.ndarray | None = None

    def improved(self, train: DemoSet) -> DemoSet:
        return train.subset(self.kept_rows)


def handle_scores(
    train: DemoSet,
    scores: np.ndarray,
    *,
    strategy: str = "algorithm1",
    alpha: float = 0.10,
    k: int | None = None,
    group_by: str | None = None,
    aggregate: str = "sum",
) -> tuple[Handling, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Apply a handling strategy to per-row scores, or to per-episode sums when grouped.

    Returns (handling, kept-row mask, group labels, group scores)."""
    if group_by is None:
        handling = handle(scores, strategy, alpha, k)
        return handling, handling.kept, None, None
    labels, group_scores = group_influence(scores, train.labels(group_by), aggregate)
    handling = handle(group_scores, strategy, alpha, k)
    kept_rows = ~rows_of_groups(train.labels(group_by), labels[handling.removed])
    return handling, kept_rows, labels, group_scores


def clean(
    train: DemoSet,
    reference: DemoSet,
    policy: str | TrainedPolicy | nn.Module = "mlp",
    *,
    detector: str | None = None,
    strategy: str = "algorithm1",
    alpha: float = 0.10,
    k: int | None = None,
    group_by: str | None = None,
    aggregate: str = "sum",
    seed: int = 0,
    l2: float | None = None,
    limiting_filter: LimitingFilter | None = None,
    quiet: bool = True,
    **influence_options,
) -> CleanResult:
    """Derive the policy (unless given), score every demonstration with ``detector`` (default
    :data:`demoscrub.detectors.DEFAULT_DETECTOR`), and handle the scores. ``seed`` seeds the
    derivation and the detector's random choices."""
    from demoscrub.detectors import DEFAULT_DETECTOR, detect

    reference = train.check_compatible(reference)
    derivation = None
    if not isinstance(policy, TrainedPolicy):
        policy, derivation = fit_policy(
            train, policy, l2=l2, seed=seed, limiting_filter=limiting_filter, quiet=quiet
        )
    result = detect(
        detector or DEFAULT_DETECTOR,
        policy,
        train,
        reference,
        seed=seed,
        quiet=quiet,
        **influence_options,
    )
    handling, kept_rows, labels, group_scores = handle_scores(
        train,
        result.influence,
        strategy=strategy,
        alpha=alpha,
        k=k,
        group_by=group_by,
        aggregate=aggregate,
    )
    return CleanResult(policy, derivation, result, handling, kept_rows, labels, group_scores)


__all__ = [
    "CleanResult",
    "Policy",
    "clean",
    "compute_influence",
    "fit_policy",
    "handle_scores",
]
