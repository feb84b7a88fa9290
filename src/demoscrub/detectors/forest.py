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
Signed like influence; r and alpha as for ``cv-residual``. Above :data:`MAX_TREE_ROWS` training
demonstrations each tree is grown on a bootstrap sample of that many rows (scikit-learn's
``max_samples``), which bounds the cost of the forest's fits; below it the forest is the
``forest`` policy's.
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
#: The most rows one tree is grown on: on 7,200 training demonstrations the forest's
#: cross-validation took 72 s with one worker (benchmarks/README.md), and a tree's cost grows
#: faster than its rows.
MAX_TREE_ROWS = 20_000


def bounded(n: int) -> dict:
    """The forest's extra parameters for ``n`` training demonstrations: each tree's bootstrap
    sample capped at :data:`MAX_TREE_ROWS` rows (as a share, so that the folds' smaller sets
    keep it valid)."""
    return {"max_samples": MAX_TREE_ROWS / n} if n > MAX_TREE_ROWS else {}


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
    extra = bounded(len(train))
    forest, _ = fit_policy(train, STAND_IN, seed=seed, **extra)
    scores = cv_residual(forest, train, reference, options, seed=seed, quiet=quiet)
    scores.diagnostics["stand_in"] = STAND_IN
    scores.diagnostics["max_samples"] = extra.get("max_samples")
    scores.diagnostics["seconds"] = {"total": time.perf_counter() - start}
    return scores
