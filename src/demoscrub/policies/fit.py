"""Deriving a policy from a demonstration set by name (eq. 1-2), with the defaults it needs."""

from __future__ import annotations

import numpy as np
from torch import nn

from demoscrub.data.checks import check_trainable
from demoscrub.data.demoset import DemoSet
from demoscrub.errors import DemoscrubError, check_choice
from demoscrub.influence import distributed
from demoscrub.influence.functional import FlatPolicy
from demoscrub.influence.loss import LossFn, mse
from demoscrub.policies.derivation import DerivationReport, derive_policy
from demoscrub.policies.io import TrainedPolicy
from demoscrub.policies.limiting_filter import LimitingFilter, nao_paper_filter
from demoscrub.policies.models import POLICIES, make_policy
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
    :class:`DemoscrubError` rather than give a policy of NaNs. Under ``torchrun`` every process
    derives theta_hat and then takes rank 0's, so that all shards score the same policy.
    """
    check_trainable(train)
    if isinstance(policy, str):
        name = policy
        check_choice("policy", name, POLICIES)
        if name == NaoImitationPolicy.name:
            check_layout(train.state_names, train.action_names, train.source)
            limiting_filter = limiting_filter or nao_paper_filter()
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
    if distributed.world()[1] > 1:
        flat = FlatPolicy(module)
        flat.load(distributed.broadcast_parameters(flat.theta()))
    if limiting_filter is not None:
        limiting_filter = limiting_filter.aligned(train.action_names)
    info = {"derivation": report.to_dict(), "seed": seed, "n_train": len(train)}
    return TrainedPolicy(
        module, train.state_names, train.action_names, limiting_filter, info
    ), report


def policy_l2(policy: TrainedPolicy) -> float:
    """The ridge penalty the policy was derived with (the default for its kind if unrecorded)."""
    l2 = policy.info.get("derivation", {}).get("l2")
    if l2 is None:
        l2 = default_l2(getattr(policy.module, "name", type(policy.module).__name__))
    return float(l2)
