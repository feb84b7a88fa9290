"""Saving and loading a derived policy with what it needs at run time (names, limiting filter).

Two kinds of policy model: a torch :class:`Policy` (saved as ``.pt``, plain tensors) and an
:class:`EstimatorModel` without gradients (saved as ``.joblib``: a pickle, so load only files
you trust). :func:`model_actions` predicts with either.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from demoscrub.atomic import atomic_path
from demoscrub.errors import DemoscrubError
from demoscrub.policies.estimators import EstimatorModel
from demoscrub.policies.limiting_filter import LimitingFilter
from demoscrub.policies.models import Policy, make_policy

FORMAT = "demoscrub-policy/1"
ESTIMATOR_FORMAT = "demoscrub-estimator-policy/1"
#: The suffix of each kind's policy file.
ESTIMATOR_SUFFIX, TORCH_SUFFIX = ".joblib", ".pt"

#: A policy model: a network (differentiable) or a fit/predict estimator.
PolicyModel = Policy | EstimatorModel


def model_actions(module: PolicyModel, states: np.ndarray) -> np.ndarray:
    """pi(s) for raw states [N, d] from either kind of model, without the limiting filter."""
    if isinstance(module, EstimatorModel):
        return module.predict(states)
    with torch.no_grad():
        return module(torch.as_tensor(states, dtype=torch.float64)).numpy()


def policy_name(module: PolicyModel) -> str:
    """The model's policy name (``mlp``, ``forest``, ``sklearn:...``)."""
    return getattr(module, "name", type(module).__name__)


@dataclass
class TrainedPolicy:
    """A derived policy pi_theta_hat plus its column names and optional limiting filter."""

    module: PolicyModel
    state_names: list[str]
    action_names: list[str]
    limiting_filter: LimitingFilter | None = None
    info: dict = field(default_factory=dict)

    @property
    def differentiable(self) -> bool:
        """Whether the model has parameters to differentiate (what influence functions need)."""
        return isinstance(self.module, torch.nn.Module)

    def predict(self, states: np.ndarray, filtered: bool = True) -> np.ndarray:
        """Actions for raw states [N, d], through the limiting filter unless ``filtered=False``."""
        states = np.asarray(states, dtype=np.float64)
        if states.ndim == 1:
            states = states[None]
        if states.shape[1] != len(self.state_names):
            raise DemoscrubError(
                f"policy expects {len(self.state_names)} state values, got {states.shape[1]}"
            )
        actions = model_actions(self.module, states)
        if filtered and self.limiting_filter is not None:
            actions = self.limiting_filter(actions)
        return actions


def _limits(policy: TrainedPolicy) -> dict | None:
    return None if policy.limiting_filter is None else policy.limiting_filter.to_dict()


def save_policy(policy: TrainedPolicy, path: str | Path) -> None:
    """Write the policy atomically to ``path``: a network as a torch file of plain tensors and
    lists (``.pt``), an estimator with joblib (``.joblib``)."""
    path = Path(path)
    expected = ESTIMATOR_SUFFIX if isinstance(policy.module, EstimatorModel) else TORCH_SUFFIX
    if path.suffix.lower() != expected:
        raise DemoscrubError(
            f"{path}: a {policy_name(policy.module)} policy is saved as a {expected} file"
        )
    if isinstance(policy.module, EstimatorModel):
        _save_estimator(policy, path)
        return
    payload = {
        "format": FORMAT,
        "name": policy.module.name,
        "config": policy.module.config(),
        "state_dict": policy.module.state_dict(),
        "state_names": list(policy.state_names),
        "action_names": list(policy.action_names),
        "limiting_filter": _limits(policy),
        "info": policy.info,
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def _save_estimator(policy: TrainedPolicy, path: Path) -> None:
    import joblib

    model = policy.module
    payload = {
        "format": ESTIMATOR_FORMAT,
        "config": model.config(),
        "estimator": model.estimator_,
        "state_mean": model.state_mean_,
        "state_scale": model.state_scale_,
        "state_names": list(policy.state_names),
        "action_names": list(policy.action_names),
        "limiting_filter": _limits(policy),
        "info": policy.info,
    }
    with atomic_path(path) as tmp:
        joblib.dump(payload, tmp)


def _load_estimator(path: Path) -> TrainedPolicy:
    import joblib

    try:
        payload = joblib.load(path)
    except Exception as exc:  # unpickling a foreign file raises anything
        raise DemoscrubError(
            f"{path}: not a demoscrub policy file ({exc.__class__.__name__})"
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != ESTIMATOR_FORMAT:
        raise DemoscrubError(f"{path}: not a demoscrub policy file")
    try:
        config = dict(payload["config"])
        name = config.pop("name")
        model = EstimatorModel(
            name, config["state_dim"], config["action_dim"], config["params"],
            seed=config["seed"], features=config["features"],
        )
        model.estimator_ = payload["estimator"]
        model.state_mean_ = np.asarray(payload["state_mean"], dtype=np.float64)
        model.state_scale_ = np.asarray(payload["state_scale"], dtype=np.float64)
        recorded = _recorded(payload)
    except DemoscrubError as exc:
        raise DemoscrubError(f"{path}: damaged policy file: {exc}") from exc
    except KeyError as exc:
        raise DemoscrubError(f"{path}: damaged policy file: it lacks its {exc}") from exc
    return _trained(path, model, recorded, payload.get("info", {}))


def _recorded(payload: dict) -> tuple[list[str], list[str], LimitingFilter | None]:
    """The state and action names and the limiting filter a policy file of either kind holds."""
    limits = payload["limiting_filter"]
    return (
        [str(n) for n in payload["state_names"]],
        [str(n) for n in payload["action_names"]],
        None if limits is None else LimitingFilter.from_dict(limits),
    )


def _trained(path: Path, model: PolicyModel, recorded: tuple, info: dict) -> TrainedPolicy:
    """The policy read from ``path``, refused when its names do not fit the model."""
    state_names, action_names, limiting = recorded
    if len(state_names) != model.state_dim or len(action_names) != model.action_dim:
        raise DemoscrubError(
            f"{path}: damaged policy file: {len(state_names)} state and {len(action_names)} "
            f"action names for a policy of {model.state_dim} states and {model.action_dim} "
            "actions"
        )
    return TrainedPolicy(model, state_names, action_names, limiting, info)


def load_policy(path: str | Path) -> TrainedPolicy:
    """Read a policy written by :func:`save_policy` (either kind, by its suffix)."""
    path = Path(path)
    if not path.exists():
        raise DemoscrubError(f"{path}: no such file")
    if path.suffix.lower() == ESTIMATOR_SUFFIX:
        return _load_estimator(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several unrelated types for a foreign file
        raise DemoscrubError(
            f"{path}: not a demoscrub policy file ({exc.__class__.__name__})"
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise DemoscrubError(f"{path}: not a demoscrub policy file")
    try:
        config = dict(payload["config"])
        module = make_policy(payload["name"], **config)
        module.load_state_dict(payload["state_dict"])
        recorded = _recorded(payload)
    except DemoscrubError as exc:
        raise DemoscrubError(f"{path}: damaged policy file: {exc}") from exc
    except KeyError as exc:
        raise DemoscrubError(f"{path}: damaged policy file: it lacks its {exc}") from exc
    except (TypeError, ValueError, RuntimeError) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DemoscrubError(f"{path}: damaged policy file: {reason}") from exc
    module.eval()
    return _trained(path, module, recorded, payload.get("info", {}))
