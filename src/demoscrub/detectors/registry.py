"""Detectors by name.

``paper``: the seed paper's influence on the mean reference loss (eq. 11).
``residual``: tau - L(z_n), the policy's loss on each demonstration against the chi-square
outlier tolerance tau (:mod:`demoscrub.detectors.residual`).
``refit-residual``: the same at a policy re-fitted without the first pass's negatives and with
the reference set (:mod:`demoscrub.detectors.refit`).
``cv-residual`` (the default): held-out losses, each fold of episodes predicted by a policy
re-fitted without it and without the re-fit's outliers (:mod:`demoscrub.detectors.crossval`).
docs/detectors.md compares them.
"""

from __future__ import annotations

from collections.abc import Callable

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.crossval import cv_residual
from demoscrub.detectors.refit import refit_residual
from demoscrub.detectors.residual import residual
from demoscrub.errors import DemoscrubError
from demoscrub.influence.scores import InfluenceResult
from demoscrub.policies.io import TrainedPolicy

Detector = Callable[..., InfluenceResult]


def paper(
    policy: TrainedPolicy, train: DemoSet, reference: DemoSet, *, seed: int = 0, **options
) -> InfluenceResult:
    """The paper's detector: I_n, the influence of z_n on the mean reference loss. It makes no
    random choice; ``seed`` is accepted like every detector's."""
    from demoscrub.pipeline import compute_influence

    return compute_influence(policy, train, reference, **options)


DETECTORS: dict[str, Detector] = {
    "paper": paper,
    "residual": residual,
    "refit-residual": refit_residual,
    "cv-residual": cv_residual,
}
DEFAULT_DETECTOR = "cv-residual"


def detect(
    name: str, policy: TrainedPolicy, train: DemoSet, reference: DemoSet, **options
) -> InfluenceResult:
    """Score every training demonstration with the named detector."""
    if name not in DETECTORS:
        raise DemoscrubError(f"unknown detector {name!r}; expected one of {', '.join(DETECTORS)}")
    result = DETECTORS[name](policy, train, reference, **options)
    result.diagnostics.setdefault("detector", name)
    return result
