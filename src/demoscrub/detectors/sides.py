"""Confused sides (the Nao imitation task): does a row fit better with left and right exchanged?

Pose estimators confuse a performer's sides (OpenPose and MediaPipe both label a left wrist as the
right one now and then), and demonstrators mirror a motion they face. Either way one hypothesis
explains the row better than the row as recorded: with e(s, a) the kinematic misfit of key joints
s and angles a (:func:`~demoscrub.detectors.kinematic.misfit`),

    z_n = log e(s_n, a_n)^2 - log min(e(swap(s_n), a_n)^2, e(s_n, mirror(a_n))^2)

where swap(s) gives every left key joint its right twin's place and mirror(a) the mirror image of
the angles (the arms exchanged, rolls and yaw negated). A side-swapped state fits the recorded
angles once the labels are exchanged back; a mirrored action fits the key joints once mirrored
back. A correct row fits worse either way (z well below 0) unless its pose is symmetric, where
both fit alike (z near 0) and the confusion changes nothing a policy could learn.

The teacher's reference rows say how far above 0 the z of correct rows reaches (noise on nearly
symmetric poses): tau_s is the 97.5 % quantile of their z, at least 0, and

    score_n = tau_s - max(z_n, 0)

A row that fits worse with its sides exchanged is no more correct for it, so, as every tolerance
score is at most its tolerance, the score is at most tau_s: unbounded positive scores would
outweigh the negative ones in Algorithm 1's r (on the small ``sessions`` mirror set at 8 %, 17 of
97 rows beyond tau_s removed at alpha 0.05, none at 0.10).

It needs no policy; a key-joint error that is not a side confusion (a glitch, a snapped joint)
fits no better either way and is left to ``kinematic``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.base import Scores, positive
from demoscrub.detectors.kinematic import applies, misfit, require_layout
from demoscrub.detectors.residual import OUTLIER_QUANTILE
from demoscrub.nao.keypoints import swap_sides
from demoscrub.nao.kinematics import mirror_angles
from demoscrub.policies.io import TrainedPolicy


@dataclass(frozen=True)
class SidesOptions:
    """``iterations`` of Levenberg-Marquardt per demonstration and hypothesis."""

    iterations: int = 40

    def __post_init__(self) -> None:
        positive("iterations", self.iterations)


def side_ratios(states: np.ndarray, angles: np.ndarray, iterations: int = 40,
                squared: np.ndarray | None = None) -> np.ndarray:
    """z_n (module docstring); ``squared``: the rows' e(s, a)^2 when already known."""
    if squared is None:
        squared = misfit(states, angles, iterations) ** 2
    exchanged = np.minimum(misfit(swap_sides(states), angles, iterations),
                           misfit(states, mirror_angles(angles), iterations)) ** 2
    floor = np.finfo(float).tiny
    return np.log(np.maximum(squared, floor)) - np.log(np.maximum(exchanged, floor))


def side_tolerance(teacher_ratios: np.ndarray) -> float:
    """tau_s: the 97.5 % quantile of the teacher's own z, at least 0 (0 without teacher rows)."""
    if len(teacher_ratios) == 0:
        return 0.0
    return max(0.0, float(np.quantile(teacher_ratios, OUTLIER_QUANTILE)))


def side_scores(ratios: np.ndarray, tolerance: float) -> np.ndarray:
    """tau_s - max(z_n, 0) for the rows' z ``ratios``."""
    return tolerance - np.maximum(ratios, 0.0)


def sides(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: SidesOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """tau_s - max(z_n, 0) (module docstring), tau_s from the reference rows. The policy is not
    used; the score makes no random choice."""
    options = options or SidesOptions()
    require_layout(train, "sides")
    start = time.perf_counter()
    ratios = side_ratios(train.states, train.actions, options.iterations)
    teacher = (side_ratios(reference.states, reference.actions, options.iterations)
               if applies(reference) else np.zeros(0))
    tolerance = side_tolerance(teacher)
    scores = side_scores(ratios, tolerance)
    diagnostics = {
        "tolerance": tolerance,
        "n_negative": int((scores < 0).sum()),
        "n_train": len(train),
        "n_teacher": len(teacher),
        "seconds": {"total": time.perf_counter() - start},
    }
    return Scores(scores, diagnostics)
