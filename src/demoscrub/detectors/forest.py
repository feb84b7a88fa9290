"""``cv-forest``: the held-out residual of a random forest fitted on the same demonstrations.

``cv-residual`` asks the user's policy to predict each fold of episodes after a re-fit without
it. A network warm-started from theta_hat keeps part of what it memorised, and where the
misleading share is large its re-fits barely move (docs/detectors.md). A random forest derived
afresh on the same states and actions (100 trees, the ``forest`` policy's defaults, on the
shoulder-normalised key joints for the Nao imitation layout) has another inductive bias: it
forgets a fold completely when it is refitted without it. Its cross-validated residual
(:func:`~demoscrub.detectors.crossval.cv_residual`: the trimmed re-fit with the reference set,
folds of whole episodes, tau_cv - L(z_n, forest_{-fold(n)})) ranks the demonstrations by how far
they are from what the rest of the data, and the teacher, say; the user's policy plays no part.
Signed like influence; r and alpha as for ``cv-residual``.
"""

from __future__ import annotations

import time

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.base import Scores
from demoscrub.detectors.crossval import CrossvalOptions, cv_residual
from demoscrub.policies.fit import fit_policy
from demoscrub.policies.io import TrainedPolicy

#: The stand-in policy: a forest of the ``forest`` policy's defaults.
STAND_IN = "forest"


def cv_forest(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: CrossvalOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """``cv-residual`` of a forest fitted on ``train`` with ``seed`` (module docstring);
    ``policy`` is not used."""
    start = time.perf_counter()
    reference = train.check_compatible(reference)
    forest, _ = fit_policy(train, STAND_IN, seed=seed)
    scores = cv_residual(forest, train, reference, options, seed=seed, quiet=quiet)
    scores.diagnostics["stand_in"] = STAND_IN
    scores.diagnostics["seconds"] = {"total": time.perf_counter() - start}
    return scores
