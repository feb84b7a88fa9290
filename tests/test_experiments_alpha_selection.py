"""Choosing alpha without the test set: the reference split and the selection rule."""

from __future__ import annotations

import numpy as np
import pytest

from demoscrub.data.demoset import DemoSet
from demoscrub.errors import DemoscrubError
from demoscrub.experiments.alpha_selection import (
    distinct_removals,
    removal_sets,
    select_alpha,
    split_reference,
)
from demoscrub.handling import algorithm1

ALPHAS = tuple(round(0.05 * i, 2) for i in range(11))


def episodic_set(episodes: int = 30, frames: int = 4) -> DemoSet:
    n = episodes * frames
    rng = np.random.default_rng(0)
    return DemoSet(rng.normal(size=(n, 3)), rng.normal(size=(n, 2)),
                   ids=np.array([f"r{i}" for i in range(n)]),
                   episodes=np.repeat([f"e{e}" for e in range(episodes)], frames))


def test_split_partitions_the_reference_set_by_whole_episodes():
    reference = episodic_set()
    influence_part, validation_part = split_reference(reference, share=0.5, seed=3)
    ids = np.concatenate([influence_part.ids, validation_part.ids])
    assert sorted(ids) == sorted(reference.ids)
    assert not set(influence_part.episodes) & set(validation_part.episodes)
    assert len(influence_part) == len(reference) // 2


def test_split_is_seeded():
    reference = episodic_set()
    first = split_reference(reference, seed=1)[0].ids
    assert np.array_equal(first, split_reference(reference, seed=1)[0].ids)
    assert not np.array_equal(first, split_reference(reference, seed=2)[0].ids)


def test_split_without_episodes_splits_rows():
    reference = DemoSet(np.zeros((10, 1)), np.zeros((10, 1)))
    influence_part, validation_part = split_reference(reference, share=0.3, seed=0)
    assert (len(influence_part), len(validation_part)) == (3, 7)


@pytest.mark.parametrize("share", [0.0, 1.0, 1.5])
def test_split_rejects_a_share_outside_the_open_interval(share):
    with pytest.raises(DemoscrubError, match="share"):
        split_reference(episodic_set(), share=share)


def test_split_needs_two_episodes():
    one = DemoSet(np.zeros((4, 1)), np.zeros((4, 1)), episodes=np.array(["e"] * 4))
    with pytest.raises(DemoscrubError, match="two episodes"):
        split_reference(one)


def test_removal_sets_are_algorithm1s():
    influence = np.random.default_rng(0).normal(size=50)
    sets = removal_sets(influence, ALPHAS)
    for alpha, removed in sets.items():
        assert np.array_equal(removed, np.sort(algorithm1(influence, alpha).removed))
    assert distinct_removals(sets) == len({len(r) for r in sets.values()})


def test_select_alpha_picks_the_lowest_validation_loss_training_once_per_removal_set():
    influence = np.random.default_rng(1).normal(size=80)
    sets = removal_sets(influence, ALPHAS)
    target = len(sets[0.2])
    calls = []

    def validation_loss(removed):
        calls.append(len(removed))
        return (len(removed) - target) ** 2

    chosen = select_alpha(influence, ALPHAS, validation_loss)
    assert len(sets[chosen.alpha]) == target
    assert len(calls) == distinct_removals(sets)
    assert list(chosen.table["alpha"]) == list(ALPHAS)


def test_select_alpha_breaks_ties_towards_the_largest_alpha():
    influence = np.array([1.0, 2.0, -0.1, 3.0])  # r is small: most alphas remove nothing
    chosen = select_alpha(influence, ALPHAS, lambda removed: 1.0)
    assert chosen.alpha == max(ALPHAS)


def test_select_alpha_needs_candidates():
    with pytest.raises(DemoscrubError, match="candidate"):
        select_alpha(np.ones(3), (), lambda removed: 0.0)
