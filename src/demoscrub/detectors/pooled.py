"""Episode-level residuals: what a single row's loss cannot see.

A careless operator, a demonstrator with an offset on some joints, or a lagging operator records a
whole episode a little wrong: each row's held-out loss is only somewhat high, within the spread of
hard but correct rows, but every row of the episode is. Averaging the held-out losses of an
episode's rows separates it from the correct episodes, whose averages vary far less than their
rows do.

    score_n = tau_ep - mean_{m in episode(n)} L(z_m, theta_{-fold(m)})

tau_ep is the outlier tolerance of the episode means, by the same 97.5 % rule as the row-level
tolerance (:mod:`demoscrub.detectors.residual`), taken on the log scale where a mean of losses is
close to symmetric: exp(median + z_0.975 * 1.4826 * MAD) of the log episode means. The median and
the MAD keep it insensitive to up to half of the episodes being wrong.

``cv-combined`` flags a row when either its own held-out loss or its episode's mean is beyond
tolerance: score_n = min(row score, episode score), both in units of the loss.
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd
from scipy.special import ndtri

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.base import Scores
from demoscrub.detectors.crossval import CrossvalOptions, held_out_losses
from demoscrub.detectors.residual import OUTLIER_QUANTILE, outlier_tolerance
from demoscrub.errors import DemoscrubError
from demoscrub.policies.io import TrainedPolicy

#: The robust standard deviation of a normal variable is 1.4826 median absolute deviations.
MAD_TO_STD = 1.4826


def episode_means(losses: np.ndarray, episodes: np.ndarray) -> np.ndarray:
    """Every row's episode's mean loss [N]."""
    codes, _ = pd.factorize(np.asarray(episodes))
    sums = np.bincount(codes, weights=losses)
    counts = np.bincount(codes)
    return (sums / counts)[codes]


def episode_tolerance(means: np.ndarray, codes: np.ndarray, quantile: float = OUTLIER_QUANTILE):
    """tau_ep from one mean per episode (module docstring)."""
    _, first = np.unique(codes, return_index=True)
    logs = np.log(np.maximum(means[first], np.finfo(float).tiny))
    centre = np.median(logs)
    spread = MAD_TO_STD * np.median(np.abs(logs - centre))
    return float(np.exp(centre + ndtri(quantile) * spread))


def episode_scores(losses: np.ndarray, episodes: np.ndarray) -> tuple[np.ndarray, float]:
    """(tau_ep - the mean loss of each row's episode, tau_ep)."""
    codes, _ = pd.factorize(np.asarray(episodes))
    means = episode_means(losses, episodes)
    tolerance = episode_tolerance(means, codes)
    return tolerance - means, tolerance


def _needs_episodes(train: DemoSet, name: str) -> np.ndarray:
    if train.episodes is None or len(pd.unique(train.episodes)) in (0, len(train)):
        raise DemoscrubError(
            f"{train.source}: --detector {name} pools the rows of each episode and needs an "
            "'episode' column with several rows per episode"
        )
    return train.episodes


def _pooled(policy, train, reference, options, seed, quiet, combine: bool) -> Scores:
    name = "cv-combined" if combine else "cv-episode"
    episodes = _needs_episodes(train, name)
    start = time.perf_counter()
    held = held_out_losses(policy, train, reference, options, seed=seed, quiet=quiet)
    pooled, episode_tol = episode_scores(held.losses, episodes)
    scores = pooled
    diagnostics = {"episode_tolerance": episode_tol}
    if combine:
        row_tol = outlier_tolerance(held.losses[held.kept], train.action_dim)
        scores = np.minimum(row_tol - held.losses, pooled)
        diagnostics["tolerance"] = row_tol
    diagnostics |= {
        "n_negative": int((scores < 0).sum()),
        **held.diagnostics,
        "seconds": {"total": time.perf_counter() - start},
    }
    return Scores(scores, diagnostics)


def cv_episode(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: CrossvalOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """tau_ep - the mean held-out loss of the row's episode (module docstring)."""
    return _pooled(policy, train, reference, options, seed, quiet, combine=False)


def cv_combined(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: CrossvalOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """min(row-level, episode-level) held-out residual score (module docstring)."""
    return _pooled(policy, train, reference, options, seed, quiet, combine=True)
