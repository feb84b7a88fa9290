"""Careless operators: whole episodes recorded with noise from one frame to the next.

A careless operator's every angle is off by a large error that changes from frame to frame. Each
row's loss is only somewhat high, within the spread of hard but correct rows (on the benchmark's
small real-motion ``mocap`` sets, AUROC 0.92 for the held-out loss), but the episode's trajectory is
rough where a person's recorded motion is smooth. With p_t the policy's action for frame t and
r_t = a_t - p_t, the deviation of a frame's residual from its neighbours',

    e_t = r_t - (r_{t-1} + r_{t+1}) / 2        (r_t - r_{t+-1} at an episode's ends)

cancels what changes slowly over a few frames (a correct demonstrator's steady error, the
policy's own error on a hard pose, an offset) and keeps the frame's own noise: noise of variance
s^2 independent between frames gives Var e_t = 1.5 s^2 (2 s^2 at the ends). Each action's e is
scaled to the noise, u_t = e_t / sqrt(1.5) (sqrt(2) at the ends), and divided by the robust
spread of its u over all rows; a frame's jitter is j_t = mean_k (u_tk / spread_k)^2 (1 on average
for noise alike on every frame), and an episode's J is the median of its frames' (one glitch in
an episode does not raise it). Then

    score_n = tau_J - J_{episode(n)}

tau_J is the outlier tolerance of the episodes' J by the 97.5 % rule on the log scale (as
``cv-episode``'s, :mod:`demoscrub.detectors.pooled`), with the centre and spread taken from the
shortest half of the log J (Rousseeuw's SHORTH: the middle of the shortest interval holding half
the episodes, and its half-width over 0.674, times Rousseeuw and Leroy's small-sample factor
1 + 5 / (n - 1): the shortest of many windows is too short in a small sample, and without the
factor 3-5 % of 20-40 correct episodes fell beyond the 97.5 % rule), not from the median and
MAD: careless episodes all lie on one side, and where a third of the episodes are careless the
median and MAD move so far toward them that none is beyond tolerance, while the shortest half
stays among the correct ones. The price: the shortest half is a noisier estimate than the MAD
(it converges as n^(-1/3)), so in some sets it puts a few more correct episodes beyond tau_J.

Where a third of the episodes are careless, the shortest half of all of them holds three
quarters of the correct ones and so is about 1.7 times as wide as a correct half: tau_J lies far
out, among the careless episodes (on the small ``sessions`` set at 32 % it kept 12 of 29). So
the shortest half only starts it: the tolerance is then re-estimated from the episodes within it
(their mean and standard deviation of log J, corrected for a normal cut at the 97.5 % quantile),
and again, until the episodes within it stay the same (:func:`reweighted_tolerance`, the
reweighting step of robust location and scale estimators). The careless episodes beyond the
first tolerance do not pull it out again; correct ones are a normal sample cut where the rule
cuts it, so the correction keeps tau_J where it belongs on a clean set.

It needs the rows of an episode in time order, as :mod:`demoscrub.detectors.temporal` does; where
a moment has several camera views the frames are the moments (their median action and mean
prediction), and every view gets its moment's score. Episodes of one frame say nothing (score 0).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.special import ndtri

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.base import Scores
from demoscrub.detectors.pooled import MAD_TO_STD
from demoscrub.detectors.residual import OUTLIER_QUANTILE
from demoscrub.detectors.temporal import moment_frames, require_frames, shifted
from demoscrub.policies.io import TrainedPolicy

#: The half-width of the shortest half of a normal sample, in standard deviations.
SHORTH_TO_STD = 1 / float(ndtri(0.75))


@dataclass(frozen=True)
class JitterOptions:
    """``jitter`` has no options: its score makes no choice."""


def frame_jitter(actions: np.ndarray, predictions: np.ndarray,
                 episodes: np.ndarray) -> np.ndarray:
    """j_t of every row (module docstring), NaN in an episode of one frame; the rows of an
    episode in time order, other episodes' rows between them or not."""
    codes, _ = pd.factorize(np.asarray(episodes))
    order = np.argsort(codes, kind="stable")
    jitter = np.empty(len(codes))
    jitter[order] = _sorted_jitter(actions[order] - predictions[order], codes[order])
    return jitter


def _sorted_jitter(residual: np.ndarray, codes: np.ndarray) -> np.ndarray:
    n = len(codes)
    before, earlier = shifted(residual, codes, -1)
    after, later = shifted(residual, codes, 1)
    neighbours = np.where((earlier & later)[:, None], (before + after) / 2,
                          np.where(earlier[:, None], before, after))
    framed = earlier | later
    if not framed.any():
        return np.full(n, np.nan)
    variance = np.where(earlier & later, 1.5, 2.0)  # of the deviation, per unit noise variance
    noise = np.where(framed[:, None], residual - neighbours, np.nan) / np.sqrt(variance)[:, None]
    spread = MAD_TO_STD * np.nanmedian(np.abs(noise - np.nanmedian(noise, axis=0)), axis=0)
    spread = np.where(spread > 1e-12, spread, 1.0)
    return ((noise / spread) ** 2).mean(axis=1)


def shorth_tolerance(values: np.ndarray, quantile: float = OUTLIER_QUANTILE) -> float:
    """exp(centre + z_quantile * spread) of the shortest half of log ``values``, with the
    small-sample factor (module docstring); the largest value with fewer than two."""
    logs = np.sort(np.log(np.maximum(values, np.finfo(float).tiny)))
    n = len(logs)
    if n < 2:
        return float(np.exp(logs.max())) if n else 0.0
    h = n // 2 + 1
    widths = logs[h - 1:] - logs[: n - h + 1]
    i = int(np.argmin(widths))
    centre = (logs[i] + logs[i + h - 1]) / 2
    spread = SHORTH_TO_STD * (1 + 5 / (n - 1)) * widths[i] / 2
    return float(np.exp(centre + ndtri(quantile) * spread))


#: For a normal sample cut at its 97.5 % quantile z, with l = phi(z) / Phi(z): how far the cut
#: part's mean lies below the whole one's, in the whole one's standard deviations, l, and the
#: ratio of their standard deviations, sqrt(1 - z l - l^2).
_Z = float(ndtri(OUTLIER_QUANTILE))
CUT_SHIFT = float(np.exp(-_Z**2 / 2) / np.sqrt(2 * np.pi) / OUTLIER_QUANTILE)
CUT_SPREAD = float(np.sqrt(1 - _Z * CUT_SHIFT - CUT_SHIFT**2))
#: The most re-estimations of :func:`reweighted_tolerance` (each changes which episodes lie within).
MAX_REWEIGHTS = 100


def reweighted_tolerance(values: np.ndarray) -> float:
    """tau_J of ``values`` (module docstring): :func:`shorth_tolerance`, then exp(m + z s) of
    the log values within it, s their standard deviation over :data:`CUT_SPREAD` and m their
    mean plus s :data:`CUT_SHIFT`, again until the values within stay the same; the shortest
    half's when fewer than 3 lie within."""
    logs = np.log(np.maximum(values, np.finfo(float).tiny))
    tolerance = shorth_tolerance(values)
    within = logs <= np.log(tolerance)
    for _ in range(MAX_REWEIGHTS):
        if within.sum() < 3:
            break
        spread = logs[within].std(ddof=1) / CUT_SPREAD
        tolerance = float(np.exp(logs[within].mean() + spread * (CUT_SHIFT + _Z)))
        now = logs <= np.log(tolerance)
        if (now == within).all():
            break
        within = now
    return tolerance


def episode_jitter(actions: np.ndarray, predictions: np.ndarray,
                   episodes: np.ndarray) -> tuple[np.ndarray, float]:
    """(tau_J - J of each row's episode, 0 for an episode of one frame; tau_J)."""
    codes, _ = pd.factorize(np.asarray(episodes))
    per_episode = pd.Series(frame_jitter(actions, predictions, episodes)).groupby(codes).median()
    measured = per_episode.to_numpy()
    tolerance = reweighted_tolerance(measured[~np.isnan(measured)])
    return np.nan_to_num(tolerance - measured, nan=0.0)[codes], tolerance


def jitter_scores(demos: DemoSet, predictions: np.ndarray) -> tuple[np.ndarray, float]:
    """:func:`episode_jitter` of ``demos``' frames, its rows or its moments when a moment has
    several views (:func:`~demoscrub.detectors.temporal.moment_frames`), given to every row."""
    actions, predicted, episodes, codes = moment_frames(demos, predictions)
    scores, tolerance = episode_jitter(actions, predicted, episodes)
    return scores[codes], tolerance


def jitter(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: JitterOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """tau_J - J (module docstring) from the policy's own predictions; the reference set is only
    matched to the training set, and no random choice is made."""
    train.check_compatible(reference)
    require_frames(train, "jitter")
    start = time.perf_counter()
    scores, tolerance = jitter_scores(train, policy.predict(train.states, filtered=False))
    return Scores(scores, {
        "tolerance": tolerance,
        "n_negative": int((scores < 0).sum()),
        "n_train": len(train),
        "seconds": {"total": time.perf_counter() - start},
    })
