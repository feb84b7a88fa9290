"""The seed paper's detector: the influence I_n of every training demonstration on the mean loss
over the reference set (eq. 11), from one inverse-curvature solve at theta_hat."""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import nn

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.base import Scores, positive
from demoscrub.errors import DemoscrubError, check_choice
from demoscrub.influence import distributed
from demoscrub.influence.curvature import CURVATURES
from demoscrub.influence.functional import FlatPolicy
from demoscrub.influence.loss import LossFn, mse
from demoscrub.influence.scores import ALL_SOLVERS, InfluenceResult, influence_scores
from demoscrub.policies.io import TrainedPolicy, policy_name


@dataclass(frozen=True)
class PaperOptions:
    """How the influence is computed: ``curvature`` (H of eq. 10: ``hessian`` or
    ``gauss-newton``), the inverse-curvature ``solver``, its ``damping`` (default 1e-3 x the
    largest eigenvalue), ``batch_size`` and the torch ``device`` it runs on."""

    curvature: str = "hessian"
    solver: str = "auto"
    damping: float | None = None
    batch_size: int = 8192
    device: str | None = None

    def __post_init__(self) -> None:
        check_choice("curvature", self.curvature, CURVATURES)
        check_choice("solver", self.solver, ("auto", *ALL_SOLVERS))
        if self.damping is not None and not self.damping >= 0:
            raise DemoscrubError(f"damping must be a non-negative number, got {self.damping}")
        positive("batch_size", self.batch_size)


def _device(name: str) -> torch.device:
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise DemoscrubError(f"--device {name}: not a torch device (cpu, cuda, cuda:1)") from exc
    if device.type == "cuda" and not torch.cuda.is_available():
        raise DemoscrubError(f"--device {name}: no CUDA device is available here")
    return device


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
    reference = train.check_compatible(reference)
    trained = isinstance(policy, TrainedPolicy)
    module = policy.module if trained else policy
    if not isinstance(module, nn.Module):
        raise DemoscrubError(
            f"influence functions need a differentiable policy; {policy_name(module)} has no "
            "gradient"
        )
    if l2 is None:
        l2 = policy.info.get("derivation", {}).get("l2", 0.0) if trained else 0.0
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


def paper(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: PaperOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """Score_n = I_n (eq. 11). It makes no random choice; ``seed`` is taken like every
    detector's."""
    options = options or PaperOptions()
    result = compute_influence(
        policy, train, reference, curvature=options.curvature, solver=options.solver,
        damping=options.damping, batch_size=options.batch_size, quiet=quiet,
        device=options.device,
    )
    return Scores(result.influence, result.diagnostics)
