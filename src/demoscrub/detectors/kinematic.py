"""Kinematic consistency (the Nao imitation task): do the recorded angles explain the key joints?

A demonstration pairs 2D key joints of a performer with the 8 arm angles a human recorded for
them. The robot imitates anatomically, so the angles' limb directions (the Nao's forward
kinematics) must be the performer's, seen by some camera. With the camera unknown, fit it: a
weak-perspective camera (a rotation, a translation) and the performer's three lengths (half the
shoulder width, upper arm, forearm, in pixels), 8 numbers for the 12 coordinates of the shoulders,
elbows and wrists, by batched Levenberg-Marquardt from a camera facing the performer. What no such
camera and body can explain is the misfit:

    e_n = RMS residual / half shoulder width,   score_n = tau_k - e_n^2

with tau_k the chi-square outlier tolerance (:mod:`demoscrub.detectors.residual`) of e^2 with the
fit's 4 residual degrees of freedom. No human body is a Nao's and no pose estimator is exact, so
correct rows misfit with a heavier tail than the chi-square rule assumes: on the benchmark's small
sets it flagged 7-12 % of the clean rows where it intends 2.5 %. The teacher's reference rows say
how heavy the tail is (they need no policy either): with at least :data:`MIN_TEACHER_ROWS` of them,
tau_k is widened by :func:`~demoscrub.detectors.residual.tail_scale` of their e^2 (``teacher``, the
default of ``outlier_rule``; ``gaussian`` keeps the rule), so that the training rows misfitting no
worse than the teacher's own are kept. It needs no policy: wrong or mirrored actions, an offset on a
joint, a careless operator, and pose-estimator errors in the state (left/right swaps, a joint
snapped to the other arm) all break the agreement; a lag of a few frames of a slow motion does not.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.base import Scores, positive
from demoscrub.detectors.residual import outlier_tolerance, tail_scale
from demoscrub.errors import DemoscrubError
from demoscrub.nao.kinematics import forward_kinematics
from demoscrub.policies.io import TrainedPolicy
from demoscrub.policies.nao_imitation import ACTION_NAMES, STATE_NAMES

#: Coordinates observed minus camera and body numbers fitted.
RESIDUAL_DOF = 12 - 8
#: The fewest reference rows whose misfits widen the tolerance (their 97.5 % quantile is read).
MIN_TEACHER_ROWS = 40
#: ``teacher``: the tolerance widened to the tail of the teacher's misfits; ``gaussian``: the
#: chi-square rule alone (through session 13).
OUTLIER_RULES = ("teacher", "gaussian")


@dataclass(frozen=True)
class KinematicOptions:
    """``iterations`` of Levenberg-Marquardt per demonstration, and the ``outlier_rule`` of the
    tolerance (:data:`OUTLIER_RULES`)."""

    iterations: int = 40
    outlier_rule: str = "teacher"

    def __post_init__(self) -> None:
        positive("iterations", self.iterations)
        if self.outlier_rule not in OUTLIER_RULES:
            raise DemoscrubError(f"unknown outlier rule {self.outlier_rule!r}; expected one of "
                                 f"{', '.join(OUTLIER_RULES)}")


def applies(train: DemoSet) -> bool:
    """Whether the set has the Nao imitation layout (key joints -> the 8 arm angles)."""
    return tuple(train.state_names) == STATE_NAMES and tuple(train.action_names) == ACTION_NAMES


def require_layout(train: DemoSet, name: str) -> None:
    """Refuse, in one line naming the layout needed, a set without the Nao imitation layout."""
    if not applies(train):
        raise DemoscrubError(
            f"{train.source}: --detector {name} needs the Nao imitation layout (states "
            f"{', '.join(STATE_NAMES[:2])}, ...; actions {', '.join(ACTION_NAMES[:2])}, ...)"
        )


def limb_directions(angles: np.ndarray) -> np.ndarray:
    """Unit upper-arm and forearm directions [N, 4, 3] (left upper, left fore, right upper,
    right fore) of the Nao poses ``angles`` [N, 8]."""
    points = forward_kinematics(angles)  # rows LShoulder, LElbow, LWrist, RShoulder, ...
    limbs = np.stack([points[:, 1] - points[:, 0], points[:, 2] - points[:, 1],
                      points[:, 4] - points[:, 3], points[:, 5] - points[:, 4]], axis=1)
    return limbs / np.linalg.norm(limbs, axis=-1, keepdims=True)


def _skew(k: torch.Tensor) -> torch.Tensor:
    """The cross-product matrices [N, 3, 3] of vectors [N, 3]."""
    zero = torch.zeros_like(k[:, 0])
    return torch.stack([
        torch.stack([zero, -k[:, 2], k[:, 1]], -1),
        torch.stack([k[:, 2], zero, -k[:, 0]], -1),
        torch.stack([-k[:, 1], k[:, 0], zero], -1),
    ], 1)


def _angle_and_axis(axis_angle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(theta [N, 1, 1], the unit axis k [N, 3]) of axis-angles [N, 3], theta never 0."""
    angle = torch.sqrt((axis_angle * axis_angle).sum(-1) + 1e-24)[:, None, None]
    return angle, axis_angle / angle[:, :, 0]


def _rotation_t(axis_angle: torch.Tensor) -> torch.Tensor:
    """R^T [N, 3, 3] of the rotations by axis-angles [N, 3] (Rodrigues, entry by entry)."""
    angle, k = _angle_and_axis(axis_angle)
    skew = _skew(k)
    # skew @ skew = k k^T - (k . k) I, and R^T = I - sin skew + (1 - cos) skew @ skew.
    eye = torch.eye(3, dtype=axis_angle.dtype)
    square = k[:, :, None] * k[:, None, :] - (k * k).sum(-1)[:, None, None] * eye
    return eye - torch.sin(angle) * skew + (1 - torch.cos(angle)) * square


def _outer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a b^T [N, 3, 3] of vectors [N, 3]."""
    return a[:, :, None] * b[:, None, :]


def _rotation_t_derivatives(axis_angle: torch.Tensor) -> torch.Tensor:
    """d R^T / d axis_angle[:, j] for j = 0, 1, 2: [3, N, 3, 3], differentiating
    :func:`_rotation_t` by hand (forward-mode autodiff here imported torch's compiler, 0.7 s of
    every command that ran the detector). Products of cross-product matrices are written as
    outer products, [a]x [b]x = b a^T - (a . b) I: batched 3 x 3 products were most of the
    Jacobian's time."""
    angle, k = _angle_and_axis(axis_angle)
    skew = _skew(k)
    eye = torch.eye(3, dtype=k.dtype)
    square = _outer(k, k) - (k * k).sum(-1)[:, None, None] * eye
    sin, cos = torch.sin(angle), torch.cos(angle)
    out = []
    for j in range(3):
        d_angle = k[:, j, None, None]  # d theta / d a_j
        d_k = (eye[j] - k * k[:, j, None]) / angle[:, :, 0]
        # d_skew @ skew + skew @ d_skew
        d_square = _outer(k, d_k) + _outer(d_k, k) - 2 * (k * d_k).sum(-1)[:, None, None] * eye
        out.append(-cos * d_angle * skew - sin * _skew(d_k) + sin * d_angle * square
                   + (1 - cos) * d_square)
    return torch.stack(out)


def _points(params: torch.Tensor, limbs: torch.Tensor) -> torch.Tensor:
    """The performers' shoulders, elbows and wrists [N, 6, 3] (state order) in their own frame
    (x towards the camera, y to the performer's left, z up), lengths exp(params[:, 5:8])."""
    half, upper, fore = torch.exp(params[:, 5:8]).unbind(-1)
    zero = torch.zeros_like(half)
    offset = torch.stack([zero, half, zero], dim=-1)
    left_elbow = offset + upper[:, None] * limbs[:, 0]
    right_elbow = -offset + upper[:, None] * limbs[:, 2]
    return torch.stack([
        offset, -offset, left_elbow, right_elbow,
        left_elbow + fore[:, None] * limbs[:, 1], right_elbow + fore[:, None] * limbs[:, 3],
    ], dim=1)


def _image(seen: torch.Tensor) -> torch.Tensor:
    """Image coordinates [..., 6, 2] of points [..., 6, 3] turned into the camera's frame: a camera
    facing the performer sees the performer's left (y) on its right, and up (z) as minus image y."""
    return torch.stack([seen[..., 1], -seen[..., 2]], dim=-1)


def _project(params: torch.Tensor, limbs: torch.Tensor) -> torch.Tensor:
    """The 12 state coordinates [N, 12] (LShoulder, RShoulder, LElbow, RElbow, LWrist, RWrist;
    x, y) of performers with lengths exp(params[:, 5:8]) seen by weak-perspective cameras
    (rotation params[:, :3], translation params[:, 3:5]); ``limbs`` [N, 4, 3] as
    :func:`limb_directions` gives them."""
    seen = _points(params, limbs) @ _rotation_t(params[:, :3]).transpose(1, 2)
    return (_image(seen) + params[:, None, 3:5]).reshape(len(params), -1)


def _seen(points: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """Image coordinates [N, P, 2] of points [N, P, 3] under the image rows [N, 2, 3] of a
    camera (:func:`_image` of R^T points), as sums of products: batched 6 x 3 by 3 x 3 products
    were slower."""
    p, r = points[:, :, None], rows[:, None]
    return p[..., 0] * r[..., 0] + p[..., 1] * r[..., 1] + p[..., 2] * r[..., 2]


def _jacobian_t(params: torch.Tensor, limbs: torch.Tensor) -> torch.Tensor:
    """(d _project / d params)^T [N, 8, 12], in closed form: per-row autodiff of the
    projection was most of the detector's time."""
    n = len(params)
    sign = torch.tensor([1.0, -1.0], dtype=params.dtype)[:, None]
    # The image's x is the camera frame's y, its y minus the frame's z: rows 1 and 2 of R^T.
    rows = _rotation_t(params[:, :3])[:, 1:] * sign
    d_rows = _rotation_t_derivatives(params[:, :3])[:, :, 1:] * sign
    points = _points(params, limbs)
    half, upper, fore = torch.exp(params[:, 5:8]).unbind(-1)
    out = torch.zeros(n, 8, 6, 2, dtype=params.dtype)
    for j in range(3):
        out[:, j] = _seen(points, d_rows[j])
    out[:, 3, :, 0] = 1.0
    out[:, 4, :, 1] = 1.0
    # Every point moves by half along +-y, the elbows and wrists by upper along the upper arm,
    # the wrists by fore along the forearm.
    out[:, 5] = (half[:, None] * rows[:, :, 1])[:, None] * torch.tensor(
        [1.0, -1.0] * 3, dtype=params.dtype)[None, :, None]
    upper_arms = upper[:, None, None] * _seen(limbs[:, [0, 2]], rows)
    out[:, 6, 2:4] = upper_arms
    out[:, 6, 4:6] = upper_arms
    out[:, 7, 4:6] = fore[:, None, None] * _seen(limbs[:, [1, 3]], rows)
    return out.reshape(n, 8, 12)


#: A fit has settled when a step lowers its cost by at most this share (or the damping is
#: at its cap). 1e-8 instead of 1e-12 (session 20): on the 10,000-row key-joint set the misfits
#: move by at most 1.3e-6 of themselves, `kinematic`'s removals stay the same at alphas 0.05-0.2,
#: and the fits take 0.68x the time (benchmarks/kinematic_fit.py); 1e-6 changed the removals.
SETTLED = 1e-8


def _fit(params, limbs, observed, iterations):
    """Batched Levenberg-Marquardt from ``params``; returns the final squared residual norms.

    Settled fits leave the batch, so that the iterations cost what the slowest fits need.
    """
    final = torch.empty(len(observed), dtype=torch.float64)
    rows = torch.arange(len(observed))
    damping = torch.full((len(observed),), 1e-3, dtype=torch.float64)
    current = _project(params, limbs) - observed
    cost = (current**2).sum(1)
    eye = torch.eye(8, dtype=torch.float64)
    for _ in range(iterations):
        if not len(rows):
            break
        jac_t = _jacobian_t(params, limbs)
        normal = jac_t @ jac_t.transpose(1, 2)
        scaled = normal + damping[:, None, None] * (
            torch.diagonal(normal, dim1=1, dim2=2)[:, :, None] * eye + 1e-9 * eye
        )
        step = torch.linalg.solve(scaled, -(jac_t @ current[:, :, None]))[..., 0]
        candidate = params + step
        new = _project(candidate, limbs) - observed
        new_cost = (new**2).sum(1)
        better = new_cost < cost
        settled = (better & (cost - new_cost <= SETTLED * cost)) | (~better & (damping >= 1e9))
        params = torch.where(better[:, None], candidate, params)
        current = torch.where(better[:, None], new, current)
        cost = torch.where(better, new_cost, cost)
        damping = torch.where(better, damping / 3, damping * 4).clamp(1e-9, 1e9)
        final[rows[settled]] = cost[settled]
        going = ~settled
        rows, params, limbs, observed = rows[going], params[going], limbs[going], observed[going]
        current, cost, damping = current[going], cost[going], damping[going]
    final[rows] = cost
    return final


#: Starting turns of the camera about the vertical axis (rad): the fit keeps the best of them.
STARTS = (0.0, -0.5, 0.5)


def misfit(states: np.ndarray, angles: np.ndarray, iterations: int = 40) -> np.ndarray:
    """e_n (module docstring) for key joints ``states`` [N, 12] and angles [N, 8]."""
    observed = torch.as_tensor(states, dtype=torch.float64)
    limbs = torch.as_tensor(limb_directions(angles), dtype=torch.float64)
    joints = observed.reshape(-1, 6, 2)
    centre = (joints[:, 0] + joints[:, 1]) / 2
    half = (joints[:, 0] - joints[:, 1]).norm(dim=-1).clamp_min(1.0) / 2
    upper = ((joints[:, 2] - joints[:, 0]).norm(dim=-1)
             + (joints[:, 3] - joints[:, 1]).norm(dim=-1)).clamp_min(2.0) / 2
    fore = ((joints[:, 4] - joints[:, 2]).norm(dim=-1)
            + (joints[:, 5] - joints[:, 3]).norm(dim=-1)).clamp_min(2.0) / 2
    lengths = torch.stack([half.log(), upper.log(), fore.log()], dim=1)
    best = None
    for turn in STARTS:
        axis = torch.zeros(len(observed), 3, dtype=torch.float64)
        axis[:, 2] = turn
        cost = _fit(torch.cat([axis, centre, lengths], dim=1), limbs, observed, iterations)
        best = cost if best is None else torch.minimum(best, cost)
    # Relative to the shoulders as seen, which no fit can shrink.
    return (torch.sqrt(best / 12) / half).numpy()


def kinematic_scores(states: np.ndarray, actions: np.ndarray, iterations: int = 40,
                     scale: float = 1.0):
    """(tau_k - e_n^2 for every demonstration, tau_k), tau_k widened by ``scale``."""
    return scores_of_misfit(misfit(states, actions, iterations) ** 2, scale)


def scores_of_misfit(squared: np.ndarray, scale: float = 1.0) -> tuple[np.ndarray, float]:
    """(tau_k - e_n^2, tau_k) from the squared misfits e_n^2 of the demonstrations judged, the
    chi-square tolerance widened by ``scale`` (:func:`teacher_scale`)."""
    tolerance = scale * outlier_tolerance(squared, RESIDUAL_DOF)
    return tolerance - squared, tolerance


def teacher_scale(*references: DemoSet, iterations: int = 40) -> float:
    """How much heavier-tailed than the chi-square rule the teacher's own squared misfits (of
    every row of ``references``) are (:func:`~demoscrub.detectors.residual.tail_scale`, at
    least 1); 1 with fewer than :data:`MIN_TEACHER_ROWS` rows, or off the Nao layout."""
    sets = [r for r in references if applies(r)]
    if sum(len(r) for r in sets) < MIN_TEACHER_ROWS or len(sets) < len(references):
        return 1.0
    squared = np.concatenate([misfit(r.states, r.actions, iterations) ** 2 for r in sets])
    return tail_scale(squared, RESIDUAL_DOF)


def kinematic(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: KinematicOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """tau_k - e_n^2 (module docstring), tau_k widened to the tail of the reference rows' own
    misfits under the ``teacher`` rule. The policy is not used; the score makes no random
    choice."""
    options = options or KinematicOptions()
    require_layout(train, "kinematic")
    start = time.perf_counter()
    teacher = options.outlier_rule == "teacher"
    scale = teacher_scale(reference, iterations=options.iterations) if teacher else 1.0
    scores, tolerance = kinematic_scores(train.states, train.actions, options.iterations, scale)
    diagnostics = {
        "tolerance": tolerance,
        "tolerance_scale": scale,
        "n_negative": int((scores < 0).sum()),
        "n_train": len(train),
        "seconds": {"total": time.perf_counter() - start},
    }
    return Scores(scores, diagnostics)
