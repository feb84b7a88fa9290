"""Choosing Algorithm 1's threshold alpha without the test set.

The paper swept alpha on its test set. A product has only the training and reference sets, so the
reference set is split in two: one part plays the reference set of eq. 3-11 (the influence is
computed on it), the other validates (the improved policy's loss on it). The chosen alpha is the
one whose improved policy has the lowest validation loss.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from demoscrub.data.demoset import DemoSet
from demoscrub.errors import DemoscrubError
from demoscrub.handling import algorithm1

#: Share of the reference set's episodes that the influence is computed on.
INFLUENCE_SHARE = 0.5


@dataclass
class AlphaSelection:
    """The chosen alpha and, per candidate, its removal count and validation loss."""

    alpha: float
    table: pd.DataFrame


def split_reference(
    reference: DemoSet, share: float = INFLUENCE_SHARE, seed: int = 0
) -> tuple[DemoSet, DemoSet]:
    """Split the reference set by episode into (influence part, validation part).

    Whole episodes go to one side, so that near-duplicate frames of one recording cannot make the
    validation part look like the part the influence was computed on. Episodes are shuffled
    (seeded) and taken until ``share`` of the demonstrations is reached.
    """
    if not 0.0 < share < 1.0:
        raise DemoscrubError(f"the influence share of the reference set must lie in (0, 1), "
                             f"got {share}")
    groups = reference.episodes if reference.episodes is not None else np.arange(len(reference))
    labels, inverse = np.unique(groups, return_inverse=True)
    if len(labels) < 2:
        raise DemoscrubError(f"{reference.source}: splitting the reference set needs at least "
                             "two episodes")
    order = np.random.default_rng(seed).permutation(len(labels))
    sizes = np.bincount(inverse, minlength=len(labels))[order]
    taken = np.searchsorted(np.cumsum(sizes), share * len(reference)) + 1
    taken = int(np.clip(taken, 1, len(labels) - 1))
    in_influence = np.isin(inverse, order[:taken])
    return reference.subset(in_influence), reference.subset(~in_influence)


def removal_sets(influence: np.ndarray, alphas: Sequence[float]) -> dict[float, np.ndarray]:
    """Algorithm 1's removed indices (sorted) for every candidate alpha."""
    return {float(alpha): np.sort(algorithm1(influence, alpha).removed) for alpha in alphas}


def distinct_removals(removals: dict[float, np.ndarray]) -> int:
    """How many different removal sets, hence trainings, the candidates need."""
    return len({removed.tobytes() for removed in removals.values()})


def select_alpha(
    influence: np.ndarray,
    alphas: Sequence[float],
    validation_loss: Callable[[np.ndarray], float],
) -> AlphaSelection:
    """The alpha whose Algorithm 1 removal gives the lowest validation loss.

    ``influence`` is computed on the influence part of the reference set; ``validation_loss``
    maps removed indices to the validation-part loss of the policy trained without them (it is
    called once per distinct removal set). Among equal losses the largest alpha wins: it removes
    the least.
    """
    if not len(alphas):
        raise DemoscrubError("alpha selection needs at least one candidate alpha")
    losses: dict[bytes, float] = {}
    rows = []
    for alpha, removed in removal_sets(influence, alphas).items():
        key = removed.tobytes()
        if key not in losses:
            losses[key] = float(validation_loss(removed))
        rows.append({"alpha": alpha, "n_removed": len(removed), "validation_loss": losses[key]})
    table = pd.DataFrame(rows)
    best = table["validation_loss"].min()
    alpha = float(table.loc[table["validation_loss"] == best, "alpha"].max())
    return AlphaSelection(alpha, table)
