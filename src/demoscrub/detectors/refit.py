"""Re-fit and re-score: the residual detector on a policy re-derived without its outliers and
with the teacher's reference set.

With many misleading demonstrations the policy itself is misled (an MSE fit moves towards the
average of the wrong poses): it fits some of them well and their correct neighbours badly. One
robust re-fit repairs that, as in least trimmed squares: derive the policy again, warm-started,
without the demonstrations the first pass scores negative, and with the reference set, whose
teacher demonstrations are correct by definition and anchor the fit where the training set
misleads it. Then every training demonstration is scored by the re-fitted policy: the removed
ones are held out, so their losses are honest predictions.

    score_n = tau_1 - L(z_n, theta_1)

with tau_1 the outlier tolerance (:mod:`demoscrub.detectors.residual`) of the kept training
demonstrations' losses: in-sample losses are compared with in-sample losses. The reference
demonstrations' own losses do not set it, since the teacher is more precise than the people who
recorded the training set.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.base import Scores, positive
from demoscrub.detectors.residual import residual_scores
from demoscrub.policies.derivation import DerivationReport
from demoscrub.policies.fit import policy_l2, refit_model
from demoscrub.policies.io import PolicyModel, TrainedPolicy

#: A trimmed fit must keep a majority of the set: beyond half, the "outliers" could be the data
#: (the 50 % breakdown point of least trimmed squares).
MAX_TRIMMED_SHARE = 0.5
#: L-BFGS iterations of a re-fit. Losses need a good fit, not the exact stationary point influence
#: functions need, and the warm start begins close to it.
REFIT_MAX_ITER = 300


def trimmed_rows(scores: np.ndarray, max_share: float = MAX_TRIMMED_SHARE) -> np.ndarray:
    """Boolean mask of the demonstrations a trimmed re-fit keeps: every non-negative score, and
    never fewer than ``1 - max_share`` of the set (the least negative are kept first)."""
    scores = np.asarray(scores, dtype=np.float64)
    keep = scores >= 0
    limit = int(np.floor(max_share * len(scores)))
    if (~keep).sum() > limit:
        keep = np.ones(len(scores), dtype=bool)
        keep[np.argsort(scores, kind="stable")[:limit]] = False
    return keep


def trimmed_refit(
    module: PolicyModel,
    train: DemoSet,
    reference: DemoSet,
    kept: np.ndarray,
    *,
    l2: float,
    max_iter: int = REFIT_MAX_ITER,
    quiet: bool = True,
) -> tuple[PolicyModel, DerivationReport | None]:
    """``module`` re-fitted on the ``kept`` training demonstrations and the reference set
    (:func:`~demoscrub.policies.fit.refit_model`: a network warm-started with the same ridge
    penalty, an estimator afresh; normalisation kept)."""
    return refit_model(
        module,
        np.vstack([train.states[kept], reference.states]),
        np.vstack([train.actions[kept], reference.actions]),
        l2=l2,
        max_iter=max_iter,
        quiet=quiet,
    )


class Refit(NamedTuple):
    """The last re-fitted module, its residual scores and tolerance, one record per round."""

    module: PolicyModel
    scores: np.ndarray
    tolerance: float
    history: list[dict]


def refit_rounds(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    *,
    rounds: int = 1,
    max_iter: int = REFIT_MAX_ITER,
    batch_size: int = 8192,
    quiet: bool = True,
) -> Refit:
    """The re-fit and re-score loop."""
    positive("rounds", rounds)
    l2 = policy_l2(policy)
    module = policy.module
    scores, tolerance = residual_scores(module, train, batch_size=batch_size)
    history = []
    for _ in range(rounds):
        kept = trimmed_rows(scores)
        module, report = trimmed_refit(
            module, train, reference, kept, l2=l2, max_iter=max_iter, quiet=quiet
        )
        scores, tolerance = residual_scores(module, train, kept, batch_size)
        history.append({
            "n_trimmed": int((~kept).sum()),
            "tolerance": tolerance,
            # An estimator's re-fit has no gradient and no iterations.
            "refit_grad_norm": None if report is None else report.grad_norm,
            "refit_iterations": None if report is None else report.iterations,
        })
    return Refit(module, scores, tolerance, history)


@dataclass(frozen=True)
class RefitOptions:
    """``rounds`` of re-fit and re-score, ``max_iter`` L-BFGS iterations per re-fit,
    ``batch_size`` demonstrations per forward pass."""

    rounds: int = 1
    max_iter: int = REFIT_MAX_ITER
    batch_size: int = 8192

    def __post_init__(self) -> None:
        for name in ("rounds", "max_iter", "batch_size"):
            positive(name, getattr(self, name))


def refit_residual(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: RefitOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """tau_1 - L(z_n, theta_1) at a policy re-fitted ``rounds`` times on the reference set and the
    training demonstrations the previous scores keep (warm start from theta_hat, the same ridge
    penalty and normalisation). ``policy`` is not modified; no random choice is made."""
    options = options or RefitOptions()
    reference = train.check_compatible(reference)
    start = time.perf_counter()
    refit = refit_rounds(
        policy, train, reference, rounds=options.rounds, max_iter=options.max_iter,
        batch_size=options.batch_size, quiet=quiet,
    )
    scores = refit.scores
    diagnostics = {
        "tolerance": refit.tolerance,
        "n_negative": int((scores < 0).sum()),
        "rounds": refit.history,
        "n_train": len(train),
        "n_reference": len(reference),
        "seconds": {"total": time.perf_counter() - start},
    }
    return Scores(scores, diagnostics)
