"""Deriving a policy from a demonstration set by name (eq. 1-2), with the defaults it needs, and
re-fitting one of either kind (network or estimator) on other demonstrations."""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from demoscrub.data.checks import check_trainable
from demoscrub.data.demoset import DemoSet
from demoscrub.errors import DemoscrubError, check_choice
from demoscrub.influence import distributed
from demoscrub.influence.functional import FlatPolicy
from demoscrub.influence.loss import LossFn, mse
from demoscrub.policies.derivation import DerivationReport, derive_policy, staged_derivation
from demoscrub.policies.estimators import (
    CLASS_PREFIX,
    ESTIMATOR_POLICIES,
    EstimatorModel,
    EstimatorReport,
    fit_estimator,
    is_estimator_policy,
    nao_layout,
)
from demoscrub.policies.io import PolicyModel, TrainedPolicy, policy_name
from demoscrub.policies.limiting_filter import LimitingFilter, nao_paper_filter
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
    precision: torch.dtype = torch.float64,
    held_out: DemoSet | None = None,
    quiet: bool = True,
    **config,
) -> tuple[TrainedPolicy, DerivationReport | EstimatorReport]:
    """Derive a policy from ``train`` (eq. 1-2): by name (``linear``, ``mlp``, ``convnet``, ...) or
    any module, trained in place. ``polish=False`` skips the Newton steps after L-BFGS, and
    ``precision=torch.float32`` runs L-BFGS in float32 (:func:`derive_policy`): a good fit at
    a fraction of the cost, for detectors that need no exact minimum (:func:`derivation_for`).
    With ``held_out`` demonstrations (the teacher's, which the fit does not see) L-BFGS stops
    early at their lowest loss (:func:`~demoscrub.policies.derivation.derive_policy`).

    An estimator policy (``knn``, ``forest``, ``gbr``, ``gp``, ``sklearn:package.module.Class``)
    is fitted instead, ``config`` its constructor's parameters
    (:mod:`demoscrub.policies.estimators`); ``l2``, ``loss_fn``, ``max_iter`` and ``polish`` do
    not apply to it. On the Nao imitation layout it reads the shoulder-normalised key joints and
    gets the paper's limiting filter, as ``nao-imitation`` does.

    Values too large to train on, and a derivation that ends in a non-finite loss, raise a
    :class:`DemoscrubError` rather than give a policy of NaNs. Under ``torchrun`` every process
    derives theta_hat and then takes rank 0's, so that all shards score the same policy.
    """
    check_trainable(train)
    if isinstance(policy, str) and is_estimator_policy(policy):
        return _fit_estimator_policy(train, policy, config, seed, limiting_filter)
    if isinstance(policy, str):
        name = policy
        if name not in POLICIES:
            choices = [*POLICIES, *ESTIMATOR_POLICIES, f"{CLASS_PREFIX}package.module.Class"]
            check_choice("policy", name, choices)
        if name == NaoImitationPolicy.name:
            check_layout(train.state_names, train.action_names, train.source)
            limiting_filter = limiting_filter or nao_paper_filter()
        module = make_policy(name, train.state_dim, train.action_dim, seed=seed, **config)
    else:
        name, module = getattr(policy, "name", type(policy).__name__), policy
    l2 = default_l2(name) if l2 is None else l2
    report = derive_policy(
        module, train.states, train.actions, l2=l2, loss_fn=loss_fn, max_iter=max_iter,
        polish=polish, precision=precision, quiet=quiet,
        held_out=None if held_out is None else (held_out.states, held_out.actions),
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


def _fit_estimator_policy(
    train: DemoSet, name: str, params: dict, seed: int, limiting_filter: LimitingFilter | None
) -> tuple[TrainedPolicy, EstimatorReport]:
    nao = nao_layout(train.state_names, train.action_names)
    if nao:
        limiting_filter = limiting_filter or nao_paper_filter()
    model, report = fit_estimator(
        name, train.states, train.actions, params, seed=seed,
        features="nao-keypoints" if nao else "raw",
    )
    if not np.isfinite(report.train_loss):
        raise DemoscrubError(
            f"{train.source}: the {name} policy's training loss is {report.train_loss:g}; its "
            "values are too large (or too far apart) to fit: rescale them"
        )
    if limiting_filter is not None:
        limiting_filter = limiting_filter.aligned(train.action_names)
    info = {"fit": report.to_dict(), "seed": seed, "n_train": len(train)}
    return TrainedPolicy(
        model, train.state_names, train.action_names, limiting_filter, info
    ), report


def policy_l2(policy: TrainedPolicy) -> float:
    """The ridge penalty the policy was derived with (the default for its kind if unrecorded)."""
    l2 = policy.info.get("derivation", {}).get("l2")
    if l2 is None:
        l2 = default_l2(policy_name(policy.module))
    return float(l2)


def refit_model(
    module: PolicyModel,
    states: np.ndarray,
    actions: np.ndarray,
    *,
    l2: float,
    max_iter: int,
    quiet: bool = True,
) -> tuple[PolicyModel, DerivationReport | None]:
    """A new model re-fitted on (states, actions) with ``module``'s normalisation kept; ``module``
    is not modified.

    A network is re-derived warm-started from its parameters (ridge ``l2``, at most ``max_iter``
    L-BFGS iterations in float32, no Newton polish: losses need a good fit, not the exact
    stationary point, and on the 10,000-row key-joint benchmark set a float32 iteration took
    half the time of a float64 one);
    an estimator is fitted afresh (nothing to warm-start, no iterations to cap) and has no
    derivation report.
    """
    if isinstance(module, EstimatorModel):
        return module.refitted(states, actions), None
    module = copy.deepcopy(module)
    report = derive_policy(
        module, states, actions, l2=l2, max_iter=max_iter, fit_normalisation=False,
        polish=False, precision=torch.float32, quiet=quiet,
    )
    return module, report


class StagedRefit:
    """:func:`refit_model` taken in stages: ``advance(n)`` runs n more L-BFGS iterations and
    :meth:`model` is the re-fit so far; after advances adding up to ``max_iter``, each but the
    last a multiple of :data:`~demoscrub.policies.derivation.LBFGS_CHUNK`, it equals
    ``refit_model(..., max_iter=max_iter)`` bit for bit. An estimator, or a linear policy solved
    in closed form, is fitted in full at once. ``module`` is not modified."""

    def __init__(self, module: PolicyModel, states: np.ndarray, actions: np.ndarray, *,
                 l2: float) -> None:
        self.steps = None
        if isinstance(module, EstimatorModel):
            self.module = module.refitted(states, actions)
        else:
            self.module = copy.deepcopy(module)
            self.steps = staged_derivation(self.module, states, actions, l2=l2)

    @property
    def iterations(self) -> int:
        """L-BFGS iterations taken so far (0 for a fit with none)."""
        return 0 if self.steps is None else self.steps.iterations

    @property
    def finished(self) -> bool:
        """Whether no further iteration can change the re-fit: fitted in full at once, or
        L-BFGS converged or stalled."""
        return self.steps is None or self.steps.descent.stopped

    def advance(self, iterations: int) -> None:
        """Up to ``iterations`` more L-BFGS iterations (none left to a fit in full)."""
        if self.steps is not None:
            self.steps.advance(iterations)

    def model(self) -> PolicyModel:
        """A copy of the re-fitted model as it stands."""
        if self.steps is not None:
            self.steps.load()
        return copy.deepcopy(self.module)


def fresh_model(
    module: PolicyModel, states: np.ndarray, actions: np.ndarray, *, l2: float, seed: int,
    max_iter: int = 1000,
) -> PolicyModel | None:
    """A model of ``module``'s kind and size derived afresh on (states, actions) alone: initial
    weights from ``seed``, its own normalisation, float32 L-BFGS (an estimator is fitted afresh).
    None for a module demoscrub cannot rebuild (a user's own network)."""
    if isinstance(module, EstimatorModel):
        return module.refitted(states, actions)
    if not isinstance(module, Policy) or module.name not in POLICIES:
        return None
    fresh = make_policy(module.name, module.state_dim, module.action_dim, seed=seed,
                        **{k: v for k, v in module.config().items()
                           if k not in ("state_dim", "action_dim")})
    derive_policy(fresh, states, actions, l2=l2, max_iter=max_iter, polish=False,
                  precision=torch.float32)
    return fresh


def derivation_for(needs_minimum: bool) -> dict:
    """``fit_policy``'s settings for a detector: the float64 L-BFGS and Newton polish that
    influence functions need when it differentiates the policy at its minimum, otherwise float32
    L-BFGS alone. On the 10,000-row key-joint benchmark set (benchmarks/clean_stages.py) the
    cheaper theta_hat moved the paper's influence to Pearson 0.95 but cv-residual's scores only
    to 0.9995."""
    if needs_minimum:
        return {"polish": True, "precision": torch.float64}
    return {"polish": False, "precision": torch.float32}
