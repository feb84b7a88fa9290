"""Leave-one-group-out effects on the reference loss, for any policy that can be re-fitted.

The paper's I_n estimates, to first order, what removing z_n does to the mean reference loss; a
policy without gradients has no first order, but it can be re-fitted. The groups are the
training set's episodes (rows when it has none), and a group's effect is

    Delta_g = L_ref(theta_{-g}) - L_ref(theta_all)

with both policies re-fitted the same way (:func:`~demoscrub.policies.fit.refit_model`: an
estimator afresh, a network warm-started from theta_hat), so that a re-fit's own change is not
taken for the group's. Positive: without it the reference loss rises (helpful); negative:
removing it helps, as with influence. Each row gets its group's effect divided by the group's
size, so the scores of an episode sum to its effect (``--group-by episode`` removes by it).

Cost: at most ``refits`` re-fits. When the G groups need no more (G + 1 <= refits) the effects are
exact: one re-fit without each group and a control on everything. With more groups each of the R
re-fits drops every group independently with probability ``drop_share`` (seeded), and Delta_g is
the coefficient of group g in a ridge regression of the R reference losses on the R x G drop
indicators (both centred), its penalty chosen by the closed-form leave-one-re-fit-out error
(PRESS) over a grid. With R < G the regression is underdetermined, and the penalty is what shares
the change of each re-fit among the groups it dropped. On the 60 episodes of the generated test
task, 60 sampled re-fits at drop share 0.3 gave effects with Pearson 0.95 against the exact ones
for a ridge policy, 0.68 for k-NN and 0.41 for a forest, whose every re-fit draws new bootstraps
(exact re-fits of a forest are as noisy: docs/policies.md); the difference in means of the re-fits
without and with each group, the regression's limit of an infinite penalty, gave 0.74, 0.59 and
0.34.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.base import Scores, positive
from demoscrub.detectors.refit import REFIT_MAX_ITER
from demoscrub.detectors.residual import demonstration_losses
from demoscrub.errors import DemoscrubError
from demoscrub.policies.fit import policy_l2, refit_model
from demoscrub.policies.io import TrainedPolicy
from demoscrub.progress import progress_bar


@dataclass(frozen=True)
class LooOptions:
    """``refits``: the most re-fits (exact effects when the groups need no more);
    ``drop_share``: the probability a sampled re-fit drops each group; ``max_iter``: L-BFGS
    iterations of a network's re-fit; ``batch_size``: demonstrations per forward pass."""

    refits: int = 200
    drop_share: float = 0.3
    max_iter: int = REFIT_MAX_ITER
    batch_size: int = 8192

    def __post_init__(self) -> None:
        if self.refits < 2:
            raise DemoscrubError(f"refits must be at least 2, got {self.refits}")
        if not 0 < self.drop_share < 1:
            raise DemoscrubError(f"drop_share must lie in (0, 1), got {self.drop_share}")
        positive("max_iter", self.max_iter)
        positive("batch_size", self.batch_size)


def training_groups(train: DemoSet) -> np.ndarray:
    """The group code (0 .. G-1) of every row: its episode, or the row itself without episodes."""
    if train.episodes is None:
        return np.arange(len(train))
    return np.unique(train.episodes, return_inverse=True)[1].reshape(-1)


def sampled_drops(n_groups: int, refits: int, drop_share: float, seed: int) -> np.ndarray:
    """[refits, G] boolean drops, each group independently with probability ``drop_share``; a
    re-fit that would drop every group keeps one (a fit needs data)."""
    drops = np.random.default_rng(seed).random((refits, n_groups)) < drop_share
    everything = drops.all(axis=1)
    drops[everything, 0] = False
    return drops


#: Ridge penalties tried, as multiples of the mean eigenvalue of the re-fits' drop kernel.
PENALTIES = np.logspace(-3, 3, 25)


def drop_effects(losses: np.ndarray, drops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Delta_g estimates [G], whether each group was both dropped and kept by some re-fit): the
    ridge coefficients of the centred losses on the centred drop indicators, with the penalty of
    the least PRESS (module docstring); 0 for a group no re-fit told apart."""
    x = drops.astype(np.float64)
    x -= x.mean(0)
    y = losses - losses.mean()
    # Kernel form: R x R, however many groups. With K = U diag(s) U^T the hat matrix of penalty
    # lam is U diag(s / (s + lam)) U^T, so every penalty costs one product.
    eigenvalues, vectors = np.linalg.eigh(x @ x.T)
    eigenvalues = np.clip(eigenvalues, 0.0, None)
    projected = vectors.T @ y
    best, coefficients = np.inf, np.zeros(drops.shape[1])
    for lam in PENALTIES * max(eigenvalues.mean(), np.finfo(float).tiny):
        shrink = eigenvalues / (eigenvalues + lam)
        leverage = (vectors**2) @ shrink
        press = np.mean(((y - vectors @ (shrink * projected)) / (1 - leverage)) ** 2)
        if press < best:
            best = press
            coefficients = x.T @ (vectors @ (projected / (eigenvalues + lam)))
    dropped = drops.sum(0)
    return coefficients, (dropped > 0) & (dropped < len(drops))


def loo(
    policy: TrainedPolicy,
    train: DemoSet,
    reference: DemoSet,
    options: LooOptions | None = None,
    *,
    seed: int = 0,
    quiet: bool = True,
) -> Scores:
    """Delta_g / |g| for every row of group g (module docstring); ``seed`` draws the sampled
    drops. ``policy`` is not modified."""
    options = options or LooOptions()
    reference = train.check_compatible(reference)
    start = time.perf_counter()
    groups = training_groups(train)
    n_groups = int(groups.max() + 1)
    if n_groups < 2:
        raise DemoscrubError(f"{train.source}: --detector loo needs at least 2 episodes")
    exact = n_groups + 1 <= options.refits
    if exact:
        # Row g drops group g; the last row drops nothing: the control.
        drops = np.vstack([np.eye(n_groups, dtype=bool), np.zeros((1, n_groups), bool)])
    else:
        drops = sampled_drops(n_groups, options.refits, options.drop_share, seed)
    l2 = policy_l2(policy)
    losses = np.empty(len(drops))
    with progress_bar("leave-group-out re-fits", len(drops), quiet) as bar:
        for r, dropped in enumerate(drops):
            keep = ~dropped[groups]
            module, _ = refit_model(
                policy.module, train.states[keep], train.actions[keep], l2=l2,
                max_iter=options.max_iter,
            )
            losses[r] = demonstration_losses(
                module, reference.states, reference.actions, options.batch_size
            ).mean()
            bar.advance()
    if exact:
        effect, seen = losses[:-1] - losses[-1], np.ones(n_groups, dtype=bool)
    else:
        effect, seen = drop_effects(losses, drops)
    scores = effect[groups] / np.bincount(groups)[groups]
    diagnostics = {
        "exact": exact,
        "groups": n_groups,
        "refits": len(drops),
        "n_negative": int((scores < 0).sum()),
        "n_train": len(train),
        "seconds": {"total": time.perf_counter() - start},
    }
    if not exact:
        diagnostics["drop_share"] = options.drop_share
        if not seen.all():
            diagnostics["warnings"] = [
                f"{int((~seen).sum())} of {n_groups} groups were dropped by none or all of the "
                f"{len(drops)} re-fits: their score is 0 (give more --refits)"
            ]
    return Scores(scores, diagnostics)
