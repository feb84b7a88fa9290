"""Saving and loading a derived policy with what it needs at run time (names, limiting filter)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from demoscrub.atomic import atomic_path
from demoscrub.errors import DemoscrubError
from demoscrub.policies.limiting_filter import LimitingFilter
from demoscrub.policies.models import Policy, make_policy

FORMAT = "demoscrub-policy/1"


@dataclass
class TrainedPolicy:
    """A derived policy pi_theta_hat plus its column names and optional limiting filter."""

    module: Policy
    state_names: list[str]
    action_names: list[str]
    limiting_filter: LimitingFilter | None = None
    info: dict = field(default_factory=dict)

    def predict(self, states: np.ndarray, filtered: bool = True) -> np.ndarray:
        """Actions for raw states [N, d], through the limiting filter unless ``filtered=False``."""
        states = np.asarray(states, dtype=np.float64)
        if states.ndim == 1:
            states = states[None]
        if states.shape[1] != len(self.state_names):
            raise DemoscrubError(
                f"policy expects {len(self.state_names)} state values, got {states.shape[1]}"
            )
        with torch.no_grad():
            actions = self.module(torch.as_tensor(states)).numpy()
        if filtered and self.limiting_filter is not None:
            actions = self.limiting_filter(actions)
        return actions


def save_policy(policy: TrainedPolicy, path: str | Path) -> None:
    """Write the policy atomically to ``path`` (a torch file of plain tensors and lists)."""
    payload = {
        "format": FORMAT,
        "name": policy.module.name,
        "config": policy.module.config(),
        "state_dict": policy.module.state_dict(),
        "state_names": list(policy.state_names),
        "action_names": list(policy.action_names),
        "limiting_filter": None
        if policy.limiting_filter is None
        else policy.limiting_filter.to_dict(),
        "info": policy.info,
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load_policy(path: str | Path) -> TrainedPolicy:
    """Read a policy written by :func:`save_policy`."""
    path = Path(path)
    if not path.exists():
        raise DemoscrubError(f"{path}: no such file")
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
        state_names = [str(n) for n in payload["state_names"]]
        action_names = [str(n) for n in payload["action_names"]]
        limits = payload["limiting_filter"]
        limiting = None if limits is None else LimitingFilter.from_dict(limits)
    except DemoscrubError as exc:
        raise DemoscrubError(f"{path}: damaged policy file: {exc}") from exc
    except KeyError as exc:
        raise DemoscrubError(f"{path}: damaged policy file: it lacks its {exc}") from exc
    except (TypeError, ValueError, RuntimeError) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DemoscrubError(f"{path}: damaged policy file: {reason}") from exc
    if len(state_names) != module.state_dim or len(action_names) != module.action_dim:
        raise DemoscrubError(
            f"{path}: damaged policy file: {len(state_names)} state and {len(action_names)} "
            f"action names for a policy of {module.state_dim} states and {module.action_dim} "
            "actions"
        )
    module.eval()
    return TrainedPolicy(module, state_names, action_names, limiting, payload.get("info", {}))
