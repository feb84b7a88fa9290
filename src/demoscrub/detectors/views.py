"""The camera views of one moment: what a multi-camera recording says that a single row cannot.

A rig of several cameras records each moment once per camera: one row per view, all with the
action the demonstrator recorded for that moment. The rows of a moment are those of one episode
with the same value in the ``frame`` column (:func:`moments`). Two things follow:

``views`` (policy-free). The views of a moment must record the same action. With m the moment's
per-joint median action over its views,

    D_n = mean_j (a_nj - m_j)^2,   score_n = tau_v - D_n

tau_v is the chi-square outlier tolerance (:mod:`demoscrub.detectors.residual`) of the D of the
rows of moments of three or more views; it is 0 where most views agree exactly (the usual case),
so any view that disagrees is negative. With two views the median is the mean and both views of
a disagreeing moment score alike. A wrong action in one view (a glitch) is found whatever the
policy; an error the whole moment shares is not (``cv-moment``).

``cv-moment``. An error of the whole moment (another behaviour, a mirror, a lag, a careless or
offset demonstrator) raises the held-out loss of every view, while each view's own detection
noise raises one. The median held-out loss of a moment's views, against the outlier tolerance of
the moments' medians (as ``cv-episode`` pools an episode, :mod:`demoscrub.detectors.pooled`),
sees the first through the second; the median ignores one wrong view of three. A row is flagged
when its own held-out loss or its moment's median is beyond tolerance:

    score_n = min(tau_cv - L(z_n), tau_mo - median_{m in moment(n)} L(z_m))
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pandas as pd

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.base import Scores
from demoscrub.detectors.crossval import CrossvalOptions, held_out_losses
from demoscrub.detectors.pooled import episode_tolerance
from demoscrub.detectors.residual import outlier_tolerance
from demoscrub.errors import DemoscrubError
from demoscrub.policies.io import TrainedPolicy

#: The column that names a row's moment within its episode.
FRAME_COLUMN = "frame"
#: Disagreements below this share of the actions' mean square are rounding, not disagreement.
ROUNDING = 1e-12


@dataclass(frozen=True)
class ViewsOptions:
    """``views`` has no options: its score makes no choice."""


def moments(demos: DemoSet) -> np.ndarray | None:
    """Codes [N] of every row's moment (its episode and ``frame``; a row without a frame is a
    moment of its own), numbered in order of first appearance; None without episodes or a
    ``frame`` column, or when no moment has two rows."""
    extra = demos.extra
    if demos.episodes is None or extra is None or FRAME_COLUMN not in extra.columns:
        return None
    frame = extra[FRAME_COLUMN].reset_index(drop=True)
    keys = pd.MultiIndex.from_arrays([pd.Index(demos.episodes), pd.Index(frame)])
    codes, _ = pd.factorize(keys)
    missing = frame.isna().to_numpy()
    if missing.any():  # a row without a frame is a moment of its own
        codes[missing] = codes.max() + 1 + np.arange(missing.sum())
        codes, _ = pd.factorize(codes)
    if (np.bincount(codes) < 2).all():
        return None
    return codes


def _require(demos: DemoSet, name: str) -> np.ndarray:
    codes = moments(demos)
    if codes is None:
        raise DemoscrubError(
            f"{demos.source}: --detector {name} needs several camera views of a moment: an "
            f"'episode' and a '{FRAME_COLUMN}' column with rows sharing both"
        )
    return codes


def per_moment(values: np.ndarray, codes: np.ndarray, statistic: str = "median") -> np.ndarray:
    """The ``statistic`` (a pandas group-by reduction) of ``values`` [N, k] over each moment's
    views, per column: [moments, k], moments in code order."""
    return pd.DataFrame(values).groupby(codes).agg(statistic).to_numpy()


def moment_median(values: np.ndarray, codes: np.ndarray) -> np.ndarray:
    """Every row's moment's median of ``values`` [N] or [N, k], per column."""
    medians = per_moment(np.asarray(values).reshape(len(codes), -1), codes)
    return medians[codes].reshape(np.shape(values))


def disagreement(actions: np.ndarray, codes: np.ndarray) -> np.ndarray:
    """D_n [N]: the mean square of each view's action from its moment's median action."""
    d = ((actions - moment_median(actions, codes)) ** 2).mean(axis=1)
    return np.where(d > ROUNDING * float((actions**2).mean()), d, 0.0)


def agreement_scores(actions: np.ndarray, codes: np.ndarray) -> tuple[np.ndarray, float]:
    """(tau_v - D_n, tau_v) (module docstring)."""
    d = disagreement(actions, codes)
    counts = np.bincount(codes)[codes]
    typical = d[counts >= 3] if (counts >= 3).any() else d
    tolerance = outlier_tolerance(typical, actions.shape[1])
    return tolerance - d, tolerance


def contradictions(agreement: np.ndarray, tolerance: float, codes: np.ndarray) -> np.ndarray:
    """Rows [N] whose action contradicts their moment: where the views agree exactly (``tolerance``
    0), a view of a moment of three or more whose action is off the moment's median records an
    action the moment did not have. With two views the median cannot say which one is wrong."""
    views_of_moment = np.bincount(codes)[codes]
    return (agreement < 0) & (views_of_moment >= 3) & (tolerance == 0)


def moment_scores(losses: np.ndarray, codes: np.ndarray) -> tuple[np.ndarray, float]:
    """(tau_mo - the median held-out loss of each row's moment, tau_mo)."""
    medians = moment_median(losses, codes)
    tolerance = episode_tolerance(medians, codes)
    return tolerance - medians, tolerance


def views(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: ViewsOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """tau_v - D_n (module docstring); the policy and the reference set are not used, and no
    random choice is made."""
    train.check_compatible(reference)
    codes = _require(train, "views")
    start = time.perf_counter()
    scores, tolerance = agreement_scores(train.actions, codes)
    return Scores(scores, {
        "tolerance": tolerance,
        "n_negative": int((scores < 0).sum()),
        "n_moments": int(codes.max() + 1),
        "n_train": len(train),
        "seconds": {"total": time.perf_counter() - start},
    })


def cv_moment(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: CrossvalOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """min(row-level, moment-level) held-out residual score (module docstring)."""
    codes = _require(train, "cv-moment")
    start = time.perf_counter()
    held = held_out_losses(policy, train, reference, options, seed=seed, quiet=quiet)
    row_tolerance = outlier_tolerance(held.losses[held.kept], train.action_dim)
    pooled, tolerance = moment_scores(held.losses, codes)
    scores = np.minimum(row_tolerance - held.losses, pooled)
    return Scores(scores, {
        "tolerance": row_tolerance,
        "moment_tolerance": tolerance,
        "n_negative": int((scores < 0).sum()),
        **held.diagnostics,
        "seconds": {"total": time.perf_counter() - start},
    })
