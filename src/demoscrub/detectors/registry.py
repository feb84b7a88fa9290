"""Detectors by name.

``paper``: the seed paper's influence on the mean reference loss (eq. 11).
``residual``: tau - L(z_n), the policy's loss on each demonstration against the chi-square
outlier tolerance tau (:mod:`demoscrub.detectors.residual`).
``refit-residual``: the same at a policy re-fitted without the first pass's negatives and with
the reference set (:mod:`demoscrub.detectors.refit`).
``cv-residual``: held-out losses, each fold of episodes predicted by a policy re-fitted without it
and without the re-fit's outliers (:mod:`demoscrub.detectors.crossval`).
``cv-episode`` and ``cv-combined``: the held-out losses pooled over each episode, alone or with the
row's own (:mod:`demoscrub.detectors.pooled`).
``kinematic``: for the Nao imitation layout, how far the recorded angles' forward kinematics,
seen by the best-fitting camera, are from the key joints (:mod:`demoscrub.detectors.kinematic`).
``sides``: for the Nao imitation layout, whether the row fits better with left and right
exchanged, in the key joints or in the angles (:mod:`demoscrub.detectors.sides`).
``temporal``: operator lag, a frame's residual along the motion the policy predicts to another
frame of its episode (:mod:`demoscrub.detectors.temporal`).
``jitter``: careless operators, an episode's residuals rough from one frame to the next where a
recorded motion is smooth (:mod:`demoscrub.detectors.jitter`).
``views``: with several camera views of a moment, how far each view's action is from the
moment's median; ``cv-moment``: the held-out losses pooled over a moment's views, with the row's
own (:mod:`demoscrub.detectors.views`).
``cv-forest``: ``cv-residual`` of a random forest fitted on the same demonstrations, policy-free
(:mod:`demoscrub.detectors.forest`).
``knn-shapley``: each demonstration's exact Shapley value for a k-NN policy on the reference set,
policy-free (:mod:`demoscrub.detectors.knn`).
``loo``: each episode's leave-one-out effect on the reference loss by re-fits, exact or sampled,
for any policy that can be re-fitted (:mod:`demoscrub.detectors.loo`).
``auto`` (the default): the candidate and the alpha whose removal gives the lowest loss on a
held-out part of the reference set, removing as little as that evidence allows
(:mod:`demoscrub.detectors.select`). docs/detectors.md compares them.
"""

from __future__ import annotations

from typing import Any

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.base import Detector, Scores
from demoscrub.detectors.crossval import CrossvalOptions, cv_residual
from demoscrub.detectors.forest import cv_forest
from demoscrub.detectors.jitter import JitterOptions, jitter
from demoscrub.detectors.kinematic import KinematicOptions, kinematic
from demoscrub.detectors.knn import KnnShapleyOptions, knn_shapley
from demoscrub.detectors.loo import LooOptions, loo
from demoscrub.detectors.paper import PaperOptions, paper
from demoscrub.detectors.pooled import cv_combined, cv_episode
from demoscrub.detectors.refit import RefitOptions, refit_residual
from demoscrub.detectors.residual import ResidualOptions, residual
from demoscrub.detectors.select import AutoOptions, auto
from demoscrub.detectors.sides import SidesOptions, sides
from demoscrub.detectors.temporal import TemporalOptions, temporal
from demoscrub.detectors.views import ViewsOptions, cv_moment, views
from demoscrub.errors import DemoscrubError, check_choice
from demoscrub.policies.io import TrainedPolicy, policy_name

DETECTORS: dict[str, Detector] = {
    d.name: d
    for d in (
        Detector(
            "paper", paper, PaperOptions, "the seed paper's influence I_n (eq. 11)",
            needs_gradient=True,
        ),
        Detector("residual", residual, ResidualOptions, "in-sample loss against tau"),
        Detector("refit-residual", refit_residual, RefitOptions, "loss after a trimmed re-fit"),
        Detector("cv-residual", cv_residual, CrossvalOptions, "held-out loss by episode folds"),
        Detector("cv-episode", cv_episode, CrossvalOptions, "held-out loss pooled per episode"),
        Detector("cv-combined", cv_combined, CrossvalOptions, "row or episode beyond tolerance"),
        Detector("cv-forest", cv_forest, CrossvalOptions, "a random forest's held-out loss"),
        Detector("views", views, ViewsOptions, "a view's action against its moment's others"),
        Detector("cv-moment", cv_moment, CrossvalOptions, "row or moment beyond tolerance"),
        Detector("kinematic", kinematic, KinematicOptions, "key joints vs the angles' kinematics"),
        Detector("sides", sides, SidesOptions, "left and right confused in state or action"),
        Detector("temporal", temporal, TemporalOptions, "a frame recording another's action"),
        Detector("jitter", jitter, JitterOptions, "an episode rough from frame to frame"),
        Detector("knn-shapley", knn_shapley, KnnShapleyOptions, "exact Shapley value, k-NN policy"),
        Detector("loo", loo, LooOptions, "leave-one-episode-out effect on the reference loss"),
        Detector("auto", auto, AutoOptions, "chosen on a held-out part of the reference set"),
    )
}
DEFAULT_DETECTOR = "auto"


def get_detector(name: str) -> Detector:
    """The detector called ``name``."""
    check_choice("detector", name, DETECTORS)
    return DETECTORS[name]


def detect(
    name: str,
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    *,
    seed: int = 0,
    quiet: bool = True,
    **options: Any,
) -> Scores:
    """Score every training demonstration with the named detector; ``options`` are the fields of
    its options dataclass (an unknown one is refused)."""
    detector = get_detector(name)
    if detector.needs_gradient and not policy.differentiable:
        usable = [d for d, known in DETECTORS.items() if not known.needs_gradient]
        raise DemoscrubError(
            f"--detector {name} needs a differentiable policy and {policy_name(policy.module)} "
            f"has no gradient; use one of {', '.join(usable)}"
        )
    scores = detector.score(
        policy, train, reference, detector.make_options(options), seed=seed, quiet=quiet
    )
    scores.diagnostics.setdefault("detector", name)
    return scores
