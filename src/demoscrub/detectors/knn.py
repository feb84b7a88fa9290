"""The k-NN Shapley detector: each demonstration's exact Shapley value for a k-NN policy.

A policy that predicts the mean action of the K training demonstrations nearest to the state (in
the training set's standardised state space) is valued on the reference set: a demonstration's
score is its Shapley value for the negated mean squared error on each reference demonstration,
averaged over them (:mod:`demoscrub.valuation.knn_shapley`). The empty set predicts the mean
training action, so the scores sum to how much better the k-NN policy does than that constant.
Positive: it brings the predictions nearer the teacher's; negative: it pulls them away. No
gradient and no parameters: it values a k-NN policy on the user's data, not the derived policy,
which may be of any kind, differentiable or not. Cost O(M N (log N + d)) for M reference and N
training demonstrations.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.base import Scores, positive
from demoscrub.policies.io import TrainedPolicy
from demoscrub.valuation.knn_shapley import REFERENCE_BATCH, knn_shapley_values


@dataclass(frozen=True)
class KnnShapleyOptions:
    """``k``: neighbours the valued policy averages (5: a mean, not a lookup of one neighbour;
    not tuned, docs/detectors.md compares k = 1); ``batch_size``: reference demonstrations
    scored at once (memory: a few arrays of batch_size x N numbers)."""

    k: int = 5
    batch_size: int = REFERENCE_BATCH

    def __post_init__(self) -> None:
        positive("k", self.k)
        positive("batch_size", self.batch_size)


def knn_shapley(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: KnnShapleyOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """Exact k-NN Shapley values on the reference set (module docstring). ``policy`` is not
    used; the score makes no random choice."""
    options = options or KnnShapleyOptions()
    reference = train.check_compatible(reference)
    start = time.perf_counter()
    values = knn_shapley_values(
        train.states,
        train.actions,
        reference.states,
        reference.actions,
        k=options.k,
        batch_size=options.batch_size,
    )
    diagnostics = {
        "k": options.k,
        "n_negative": int((values < 0).sum()),
        "n_train": len(train),
        "seconds": {"total": time.perf_counter() - start},
    }
    return Scores(values, diagnostics)
