"""The behaviour-imitation policy: key joints in pixels -> 8 Nao arm angles.

Keypoint normalisation, then the core's ConvNet, then the paper's limiting filter (Table II). The
normalisation expresses every joint relative to the shoulders: origin at their centre, unit length
the shoulder width, axes turned so the shoulder line is horizontal. Camera distance, position and
roll then barely change the input, which leaves the network the arm pose itself to learn.
"""

from __future__ import annotations

import torch

from demoscrub.errors import DemoscrubError
from demoscrub.nao.keypoints import STATE_NAMES
from demoscrub.nao.limits import JOINT_NAMES
from demoscrub.policies.models import POLICIES, ConvNetPolicy

# The key-joint layout shared with perception and the benchmark, and the Nao's action order.
ACTION_NAMES = tuple(f"action.{j}" for j in JOINT_NAMES)


def normalise_keypoints(states: torch.Tensor) -> torch.Tensor:
    """[B, 12] pixel key joints (STATE_NAMES order) -> [B, 12] in the shoulders' frame.

    x runs from the right shoulder towards the left one, y is image y (down) turned by the same
    angle, and one unit is the shoulder width.
    """
    joints = states.reshape(len(states), -1, 2)
    left, right = joints[:, 0], joints[:, 1]
    centre = 0.5 * (left + right)
    axis = left - right
    width = axis.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    cos, sin = (axis / width).unbind(-1)
    rel = (joints - centre[:, None]) / width[:, None]
    x = cos[:, None] * rel[..., 0] + sin[:, None] * rel[..., 1]
    y = -sin[:, None] * rel[..., 0] + cos[:, None] * rel[..., 1]
    return torch.stack([x, y], dim=-1).reshape(len(states), -1)


class NaoImitationPolicy(ConvNetPolicy):
    """ConvNet over shoulder-normalised key joints (6 joints x 2 coordinates -> 8 angles)."""

    name = "nao-imitation"

    def __init__(self, state_dim: int = 12, action_dim: int = 8, **config) -> None:
        if state_dim != len(STATE_NAMES) or action_dim != len(ACTION_NAMES):
            raise DemoscrubError(
                f"the nao-imitation policy maps {len(STATE_NAMES)} key-joint coordinates to "
                f"{len(ACTION_NAMES)} angles; got {state_dim} states and {action_dim} actions"
            )
        super().__init__(state_dim, action_dim, coords=2, **config)

    def fit_normalisation(self, states: torch.Tensor, actions: torch.Tensor) -> None:
        self.state_norm.fit(normalise_keypoints(states))
        self.action_norm.fit(actions)

    def features(self, states: torch.Tensor) -> torch.Tensor:
        return self.state_norm(normalise_keypoints(states))

    def config(self) -> dict:
        config = super().config()
        config.pop("coords")
        return config


def check_layout(state_names: list[str], action_names: list[str], source: str) -> None:
    """Raise unless the columns are the key-joint layout the policy expects, in its order."""
    for what, got, expected in (
        ("state", state_names, STATE_NAMES),
        ("action", action_names, ACTION_NAMES),
    ):
        if tuple(got) != expected:
            raise DemoscrubError(
                f"{source}: the nao-imitation policy needs the {what} columns "
                f"{', '.join(expected)} in this order; got {', '.join(got)}"
            )


POLICIES[NaoImitationPolicy.name] = NaoImitationPolicy
