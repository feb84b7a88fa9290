"""Cross-validated residuals: every demonstration judged by a policy that never saw it.

A policy with parameters to spare fits the demonstrations it was trained on, misleading ones
included: on 200 demonstrations a 1.3k-parameter MLP fits its misleading demonstrations almost as
well as the others, and an in-sample residual cannot tell them apart. Held-out losses can: a
misleading demonstration is predicted from its correct neighbours, and that prediction is far from
what it shows.

1. ``refit-residual`` (:mod:`demoscrub.detectors.refit`) marks the outliers of a trimmed,
   reference-anchored re-fit; they are left out of every fit below, so the folds' policies are not
   misled by them.
2. The training demonstrations are split into ``folds`` folds of whole episodes (seeded), so the
   other frames of an episode, its near-duplicates, never train the policy that judges it.
3. Per fold, the policy is re-derived (warm-started from the re-fit, same ridge penalty and
   normalisation, ``fold_max_iter`` L-BFGS iterations) on the kept demonstrations of the other
   folds and the reference set, and predicts the fold.

    score_n = tau_cv - L(z_n, theta_{-fold(n)})

tau_cv is the outlier tolerance (:mod:`demoscrub.detectors.residual`) of the held-out losses of the
demonstrations step 1 kept: held-out losses are compared with held-out losses.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.base import Scores, positive
from demoscrub.detectors.refit import (
    REFIT_MAX_ITER,
    refit_rounds,
    trimmed_refit,
    trimmed_rows,
)
from demoscrub.detectors.residual import demonstration_losses, outlier_tolerance
from demoscrub.errors import DemoscrubError
from demoscrub.fits import fit_all
from demoscrub.policies.fit import policy_l2
from demoscrub.policies.io import TrainedPolicy
from demoscrub.progress import progress_bar

#: Folds of the cross-validation: each fit sees 80 % of the kept demonstrations.
DEFAULT_FOLDS = 5
#: L-BFGS iterations of a fold's fit. It starts from the re-fit, which saw all but a fifth of its
#: data: 30, 100 and 300 iterations gave the same AUROC to 0.005 on the benchmark's sets.
FOLD_MAX_ITER = 100


def fold_assignment(train: DemoSet, folds: int, seed: int = 0) -> np.ndarray:
    """The fold (0 .. folds-1) of every training demonstration: whole episodes (single rows when
    there are no episodes) dealt round-robin in a seeded random order."""
    groups = train.episodes if train.episodes is not None else np.arange(len(train))
    unique, inverse = np.unique(groups, return_inverse=True)
    if len(unique) < 2:
        raise DemoscrubError(
            f"{train.source}: cross-validation needs at least 2 episodes, found {len(unique)}"
        )
    folds = min(folds, len(unique))
    order = np.random.default_rng(seed).permutation(len(unique))
    fold_of_group = np.empty(len(unique), dtype=np.int64)
    fold_of_group[order] = np.arange(len(unique)) % folds
    return fold_of_group[inverse]


@dataclass(frozen=True)
class CrossvalOptions:
    """``folds`` of whole episodes; ``max_iter`` L-BFGS iterations of the trimmed re-fit and
    ``fold_max_iter`` of each fold's fit; ``batch_size`` demonstrations per forward pass;
    ``workers`` folds fitted at once (default :func:`~demoscrub.fits.default_workers`; the
    scores do not depend on it)."""

    folds: int = DEFAULT_FOLDS
    max_iter: int = REFIT_MAX_ITER
    fold_max_iter: int = FOLD_MAX_ITER
    batch_size: int = 8192
    workers: int | None = None

    def __post_init__(self) -> None:
        if self.folds < 2:
            raise DemoscrubError(f"folds must be at least 2, got {self.folds}")
        for name in ("max_iter", "fold_max_iter", "batch_size"):
            positive(name, getattr(self, name))
        if self.workers is not None:
            positive("workers", self.workers)


class HeldOut(NamedTuple):
    """Held-out losses of every training demonstration, the rows the trimmed re-fit kept, the
    re-fit's own residual scores and tolerance, and what it took."""

    losses: np.ndarray
    kept: np.ndarray
    refit_scores: np.ndarray
    refit_tolerance: float
    diagnostics: dict


def held_out_losses(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: CrossvalOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> HeldOut:
    """L(z_n, theta_{-fold(n)}) for every training demonstration (module docstring, steps 1-3)."""
    options = options or CrossvalOptions()
    reference = train.check_compatible(reference)
    fold = fold_assignment(train, options.folds, seed)
    n_folds = int(fold.max() + 1)
    l2 = policy_l2(policy)
    with progress_bar("cross-validated residuals", n_folds + 1, quiet) as bar:
        refit = refit_rounds(
            policy, train, reference, max_iter=options.max_iter, batch_size=options.batch_size
        )
        kept = trimmed_rows(refit.scores)
        bar.advance()
        def fold_losses(f: int) -> np.ndarray:
            held_out = fold == f
            fitted, _ = trimmed_refit(
                refit.module, train, reference, kept & ~held_out, l2=l2,
                max_iter=options.fold_max_iter,
            )
            return demonstration_losses(
                fitted, train.states[held_out], train.actions[held_out], options.batch_size
            )

        losses = np.empty(len(train))
        each = fit_all(fold_losses, range(n_folds), options.workers, done=bar.advance)
        for f, fold_loss in enumerate(each):
            losses[fold == f] = fold_loss
    diagnostics = {
        "n_trimmed": int((~kept).sum()),
        "folds": n_folds,
        "rounds": refit.history,
        "n_train": len(train),
        "n_reference": len(reference),
    }
    return HeldOut(losses, kept, refit.scores, refit.tolerance, diagnostics)


def cv_residual(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: CrossvalOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """tau_cv - L(z_n, theta_{-fold(n)}) (module docstring); ``seed`` deals the folds.
    ``policy`` is not modified."""
    start = time.perf_counter()
    held = held_out_losses(policy, train, reference, options, seed=seed, quiet=quiet)
    tolerance = outlier_tolerance(held.losses[held.kept], train.action_dim)
    scores = tolerance - held.losses
    diagnostics = {
        "tolerance": tolerance,
        "n_negative": int((scores < 0).sum()),
        **held.diagnostics,
        "seconds": {"total": time.perf_counter() - start},
    }
    return Scores(scores, diagnostics)
