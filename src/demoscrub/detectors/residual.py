"""The residual detector: demonstrations the policy fits far worse than correct ones are fitted.

A misleading demonstration with correct near-duplicates (the other frames of its episode, the other
camera views) barely moves the policy, so its first-order effect on a reference loss recorded
elsewhere is lost in the training-vs-reference generalization gap; but the policy, fitted to its
correct neighbours, fits it badly. Its loss L(z_n) is the signal; the zero point is the chi-square
outlier rule of robust regression:

    score_n = tau - L(z_n, theta_hat),   tau = median_n L(z_n) * q(chi2_k, 0.975) / median(chi2_k)

If the k action errors of a correct demonstration were Gaussian with the typical scale, its loss
(their mean square) would exceed tau with probability 2.5 %. The median makes tau insensitive to
up to half of the set being wrong. Positive: fitted like a correct demonstration (helpful);
negative: an outlier, by the excess loss. Scores are in units of the loss, so Algorithm 1's r
(eq. 12) is the share of the total distance from tau that lies beyond it.

Why not the reference loss as the zero point: it is measured on demonstrations the policy did not
see, the training losses on ones it did, and the gap between the two is the generalization gap.
A policy that generalizes poorly fits every training demonstration better than the teacher's,
misleading ones included, and nothing would be negative.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from scipy.special import gammaincinv

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.base import Scores, positive
from demoscrub.influence.loss import mse
from demoscrub.policies.io import PolicyModel, TrainedPolicy, model_actions

#: The quantile of the chi-square outlier rule (as in Rousseeuw and Van Driessen's reweighted
#: minimum covariance determinant): 2.5 % of correct demonstrations are allowed to exceed it.
OUTLIER_QUANTILE = 0.975


def demonstration_losses(
    module: PolicyModel, states: np.ndarray, actions: np.ndarray, batch_size: int = 8192
) -> np.ndarray:
    """L(z_n, theta), the mean squared action error of the model's own output (no limiting
    filter, as in training), per row; a network or an estimator."""
    out = np.empty(len(states))
    for i in range(0, len(states), batch_size):
        predicted = torch.as_tensor(model_actions(module, states[i : i + batch_size]))
        a = torch.as_tensor(actions[i : i + batch_size], dtype=torch.float64)
        out[i : i + len(a)] = mse(predicted, a).numpy()
    return out


def outlier_tolerance(
    losses: np.ndarray, n_actions: int, quantile: float = OUTLIER_QUANTILE
) -> float:
    """tau: the loss a correct demonstration exceeds with probability ``1 - quantile``, if its
    ``n_actions`` errors are Gaussian with the scale the median loss implies."""
    return float(np.median(losses) * chi2_quantile(quantile, n_actions)
                 / chi2_quantile(0.5, n_actions))


def tail_scale(
    teacher_losses: np.ndarray, n_actions: int, quantile: float = OUTLIER_QUANTILE
) -> float:
    """How much heavier than the chi-square rule's the tail of correct demonstrations' losses is,
    judged on the teacher's: (q-quantile / median of ``teacher_losses``) over (the same ratio of
    chi2_k), at least 1. :func:`outlier_tolerance` times it is the loss the teacher's own
    demonstrations exceed with probability ``1 - quantile``, at the training set's scale: a
    demonstration the policy fits as well as it fits the teacher's is not an outlier. Real motion
    has heavy tails (rare poses), which the Gaussian rule takes for errors."""
    teacher_losses = np.asarray(teacher_losses, dtype=np.float64)
    median = float(np.median(teacher_losses)) if len(teacher_losses) else 0.0
    if median <= 0:
        return 1.0
    shape = float(np.quantile(teacher_losses, quantile)) / median
    return max(1.0, shape * chi2_quantile(0.5, n_actions) / chi2_quantile(quantile, n_actions))


def chi2_quantile(q: float, k: int) -> float:
    """The ``q`` quantile of the chi-squared distribution with ``k`` degrees of freedom (the
    inverse regularised lower incomplete gamma function: scipy.stats costs 0.3 s to import)."""
    return float(2.0 * gammaincinv(k / 2.0, q))


def residual_scores(
    module: PolicyModel, train: DemoSet, kept: np.ndarray | None = None, batch_size: int = 8192
) -> tuple[np.ndarray, float]:
    """(tau - L(z_n) for every training demonstration, tau), tau from the losses of the ``kept``
    rows (all rows when None)."""
    losses = demonstration_losses(module, train.states, train.actions, batch_size)
    typical = losses if kept is None else losses[kept]
    tolerance = outlier_tolerance(typical, train.action_dim)
    return tolerance - losses, tolerance


@dataclass(frozen=True)
class ResidualOptions:
    """``batch_size``: demonstrations per forward pass."""

    batch_size: int = 8192

    def __post_init__(self) -> None:
        positive("batch_size", self.batch_size)


def residual(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: ResidualOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """score_n = tau - L(z_n, theta_hat) (module docstring). The reference set is only matched to
    the training set's columns; the score makes no random choice."""
    options = options or ResidualOptions()
    reference = train.check_compatible(reference)
    start = time.perf_counter()
    scores, tolerance = residual_scores(policy.module, train, batch_size=options.batch_size)
    diagnostics = {
        "tolerance": tolerance,
        "n_negative": int((scores < 0).sum()),
        "n_train": len(train),
        "seconds": {"total": time.perf_counter() - start},
    }
    return Scores(scores, diagnostics)
