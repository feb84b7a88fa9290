"""Operator lag: does a frame record the action of another frame of its episode?

A lagging (or anticipating) operator records, for frame t, the action that belongs d frames
away. Over a few frames a motion moves the action only a little, so the residual's size barely
changes and the residual detectors miss it (AUROC 0.52-0.54 on the benchmark's small
``sessions`` sets). Its direction does change: the residual points along the motion the policy
predicts between the frames. With p_t the policy's action for frame t, r_t = a_t - p_t and
m_t = p_{t+d} - p_t, both divided per action by the residuals' robust spread, the log-likelihood
ratio of "a_t belongs to frame t + d" against "to frame t" under Gaussian noise is
2 <r_t, m_t> - |m_t|^2. Summed over a ``window`` of frames around t that share the shift:

    z_d = sum <r_u, m_u> / sqrt(sum |m_u|^2),   N(0, 1) when the frames record their own actions

and the shift d explains the window better than its own frames when z_d > |m| / 2 (the ratio is
above 1). A frame is flagged when for some d in +-1..``max_shift`` both hold and z_d exceeds the
97.5 % one-sided normal quantile, Bonferroni-corrected over the 2 ``max_shift`` shifts tried:

    score_t = min_d max(z_0, |m_d| / 2) - z_d

It needs the rows of an episode in time order (as every reader gives them) and says nothing
about frames that do not move: a still pose looks the same at any lag.

The normal null assumes the residuals of neighbouring frames independent; a policy's errors on a
smooth motion are not (on the benchmark's small ``sessions`` set with lags, the teacher's own
frames scored below zero at a rate of 20 %, not 2.5 %). Where the reference set has episodes of
at least :data:`MIN_TEACHER_FRAMES` frames, the teacher says where the zero point lies: the
scores of its frames under the same policy (which never saw them), and every score is raised by
how far their 2.5 % quantile lies below zero (:func:`teacher_shift`), so that the teacher's
frames are flagged at the rate the rule intends. Where a moment has several
camera views (rows sharing an episode and a ``frame``, :mod:`demoscrub.detectors.views`), the
frames are the moments: each moment's median recorded action and mean prediction over its views,
and every view gets its moment's score.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.special import ndtri

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.base import Scores, positive
from demoscrub.detectors.pooled import MAD_TO_STD
from demoscrub.detectors.residual import OUTLIER_QUANTILE
from demoscrub.detectors.views import moments, per_moment
from demoscrub.errors import DemoscrubError
from demoscrub.policies.io import TrainedPolicy

#: Frames either way a lag is looked for by default.
MAX_SHIFT = 3
#: The fewest reference frames (in episodes of more than one) whose scores set the zero point.
MIN_TEACHER_FRAMES = 40


@dataclass(frozen=True)
class TemporalOptions:
    """The shifts +-1..``max_shift`` frames tried, over a ``window`` (odd) of frames around each:
    1, the frame alone, assumes nothing about how long a lag lasts."""

    max_shift: int = MAX_SHIFT
    window: int = 1

    def __post_init__(self) -> None:
        positive("max_shift", self.max_shift)
        positive("window", self.window)
        if self.window % 2 == 0:
            raise DemoscrubError(f"window must be odd (frames either side), got {self.window}")


def applies(train: DemoSet) -> bool:
    """Whether some episode has more than one frame."""
    if train.episodes is None:
        return False
    codes, _ = pd.factorize(np.asarray(train.episodes))
    return bool((np.bincount(codes) > 1).any())


def threshold(max_shift: int) -> float:
    """z_0: the one-sided 97.5 % normal quantile, Bonferroni-corrected over 2 max_shift shifts."""
    return float(ndtri(1 - (1 - OUTLIER_QUANTILE) / (2 * max_shift)))


def shifted(values: np.ndarray, codes: np.ndarray, d: int) -> tuple[np.ndarray, np.ndarray]:
    """(values of the row d rows later, whether it is of the same episode), for rows sorted by
    episode."""
    n = len(values)
    index = np.arange(n) + d
    valid = (index >= 0) & (index < n)
    index = np.clip(index, 0, n - 1)
    valid &= codes[index] == codes
    return values[index], valid


def lag_scores(
    actions: np.ndarray,
    predictions: np.ndarray,
    episodes: np.ndarray,
    max_shift: int = MAX_SHIFT,
    window: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """(score_t of every row (module docstring), the most likely shift d: the one of the largest
    likelihood ratio, 0 where none is above 1), for the recorded ``actions`` and the policy's
    ``predictions`` [N, k]; the rows of an episode in time order."""
    codes, _ = pd.factorize(np.asarray(episodes))
    order = np.argsort(codes, kind="stable")
    codes = codes[order]
    residual = actions[order] - predictions[order]
    spread = MAD_TO_STD * np.median(np.abs(residual - np.median(residual, 0)), 0)
    spread = np.where(spread > 1e-12, spread, 1.0)
    residual, predicted = residual / spread, predictions[order] / spread
    z0 = threshold(max_shift)
    best = np.full(len(codes), z0)
    best_shift = np.zeros(len(codes), dtype=int)
    best_ratio = np.zeros(len(codes))
    half = window // 2
    for d in (*range(-max_shift, 0), *range(1, max_shift + 1)):
        later, valid = shifted(predicted, codes, d)
        motion = np.where(valid[:, None], later - predicted, 0.0)
        dot, squared = (residual * motion).sum(1), (motion**2).sum(1)
        dot_sum, squared_sum = dot.copy(), squared.copy()
        for o in (*range(-half, 0), *range(1, half + 1)):
            dot_o, same = shifted(dot, codes, o)
            squared_o, _ = shifted(squared, codes, o)
            dot_sum += np.where(same, dot_o, 0.0)
            squared_sum += np.where(same, squared_o, 0.0)
        length = np.sqrt(squared_sum)
        with np.errstate(invalid="ignore", divide="ignore"):
            z = np.where(length > 0, dot_sum / length, 0.0)
        best = np.minimum(best, np.maximum(z0, length / 2) - z)
        log_ratio = 2 * dot_sum - squared_sum
        likelier = log_ratio > best_ratio
        best_ratio = np.where(likelier, log_ratio, best_ratio)
        best_shift = np.where(likelier, d, best_shift)
    scores, shifts = np.empty_like(best), np.empty_like(best_shift)
    scores[order], shifts[order] = best, best_shift
    return scores, shifts


def require_frames(train: DemoSet, name: str) -> None:
    """Refuse ``--detector name`` on a set without episodes of several frames."""
    if not applies(train):
        raise DemoscrubError(
            f"{train.source}: --detector {name} needs episodes of more than one frame (an "
            "episode column, or a format that has episodes)"
        )


def moment_frames(
    demos: DemoSet, predictions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(actions, predictions, episodes, codes) of the frames: ``demos``' rows (codes the
    identity), or its moments when a moment has several views, each moment's median recorded
    action and mean prediction (codes: every row's moment)."""
    codes = moments(demos)
    if codes is None:
        return demos.actions, predictions, np.asarray(demos.episodes), np.arange(len(demos))
    _, first = np.unique(codes, return_index=True)
    return (per_moment(demos.actions, codes), per_moment(predictions, codes, "mean"),
            np.asarray(demos.episodes)[first], codes)


def frame_lags(
    demos: DemoSet, predictions: np.ndarray, max_shift: int = MAX_SHIFT, window: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`lag_scores` of ``demos``' frames (:func:`moment_frames`), given to every row."""
    actions, predicted, episodes, codes = moment_frames(demos, predictions)
    scores, shifts = lag_scores(actions, predicted, episodes, max_shift, window)
    return scores[codes], shifts[codes]


def teacher_shift(policy: TrainedPolicy, reference: DemoSet, max_shift: int = MAX_SHIFT,
                  window: int = 1) -> float:
    """How far below zero the (1 - 0.975) quantile of the lag scores of the teacher's own frames
    lies (0 when it does not, or with fewer than :data:`MIN_TEACHER_FRAMES` frames in episodes):
    added to every score, it makes the teacher's frames flagged at the rate the rule intends."""
    if not applies(reference):
        return 0.0
    predictions = policy.predict(reference.states, filtered=False)
    actions, predicted, episodes, _ = moment_frames(reference, predictions)
    if len(actions) < MIN_TEACHER_FRAMES:
        return 0.0
    scores, _ = lag_scores(actions, predicted, episodes, max_shift, window)
    return max(0.0, -float(np.quantile(scores, 1 - OUTLIER_QUANTILE)))


def temporal(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: TemporalOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """score_t (module docstring) from the policy's own predictions, raised by the teacher's
    :func:`teacher_shift` on the reference set; no random choice is made."""
    options = options or TemporalOptions()
    train.check_compatible(reference)
    require_frames(train, "temporal")
    start = time.perf_counter()
    predictions = policy.predict(train.states, filtered=False)
    scores, shifts = frame_lags(train, predictions, options.max_shift, options.window)
    teacher = teacher_shift(policy, reference, options.max_shift, options.window)
    scores = scores + teacher
    flagged = shifts[scores < 0]
    diagnostics = {
        "threshold": threshold(options.max_shift),
        "teacher_shift": teacher,
        "n_negative": int(len(flagged)),
        "n_train": len(train),
        "shifts": {int(d): int((flagged == d).sum()) for d in np.unique(flagged)},
        "seconds": {"total": time.perf_counter() - start},
    }
    return Scores(scores, diagnostics)
