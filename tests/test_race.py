"""`auto` stops the re-fits of proposals far behind the best after a pause of their L-BFGS, and
takes the others on as if never paused."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import make_sets

from demoscrub.cli.core import _choice_lines
from demoscrub.detectors.crossval import FOLD_MAX_ITER
from demoscrub.detectors.residual import demonstration_losses
from demoscrub.detectors.select import (
    RACE_ITER,
    AutoOptions,
    auto,
    behind,
    refit_proposals,
    removal,
    split_reference,
    validation_clusters,
)
from demoscrub.detectors.temporal import teacher_shift
from demoscrub.pipeline import fit_policy
from demoscrub.policies.derivation import LBFGS_CHUNK
from demoscrub.policies.fit import StagedRefit, policy_l2, refit_model


@pytest.fixture(scope="module")
def problem():
    """A quarter of the demonstrations misleading; an MLP derived on all of them."""
    train, ref, bad = make_sets(n_train=400, n_ref=200, bad_frac=0.25, seed=2)
    policy, _ = fit_policy(train, "mlp", seed=0, max_iter=300)
    return train, ref, policy


def parameters(module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


@pytest.mark.parametrize("stages", [(50, 50), (50, 50, 50), (100, 100)])
def test_a_refit_paused_at_the_optimisers_chunks_is_the_uninterrupted_refit(problem, stages):
    train, _, policy = problem
    keep = np.arange(len(train)) % 3 > 0
    l2 = policy_l2(policy)
    whole, _ = refit_model(policy.module, train.states[keep], train.actions[keep], l2=l2,
                           max_iter=sum(stages))
    staged = StagedRefit(policy.module, train.states[keep], train.actions[keep], l2=l2)
    before = parameters(policy.module)
    seen = []
    for stage in stages:
        staged.advance(stage)
        seen.append(parameters(staged.model()))
    assert all(stage % LBFGS_CHUNK == 0 for stage in stages[:-1])
    for got, want in zip(seen[-1], parameters(whole), strict=True):
        assert torch.equal(got, want)
    # Each pause is a different point on the way, and the warm start is left as it was.
    assert not all(torch.equal(a, b) for a, b in zip(seen[0], seen[-1], strict=True))
    assert all(torch.equal(a, b) for a, b in zip(before, parameters(policy.module), strict=True))
    assert staged.iterations == sum(stages)
    assert not staged.finished  # a budget of 100-150 iterations stops short of convergence


def test_an_estimators_refit_is_whole_at_once():
    train, _, _ = make_sets(n_train=120, n_ref=40, bad_frac=0.1, seed=0)
    policy, _ = fit_policy(train, "knn", seed=0)
    staged = StagedRefit(policy.module, train.states[:80], train.actions[:80], l2=0.0)
    assert staged.finished  # nothing a pause could save
    staged.advance(RACE_ITER)
    assert staged.iterations == 0
    np.testing.assert_array_equal(staged.model().predict(train.states),
                                  policy.module.refitted(train.states[:80], train.actions[:80])
                                  .predict(train.states))


def proposals(train, ref, policy):
    """Removing nothing, then removals by the in-sample residual rank: the worst rows first,
    then growing shares of random ones (which a re-fit soon shows to be worse)."""
    residual = np.asarray(demonstration_losses(policy.module, train.states, train.actions, 512))
    order = np.argsort(-residual)
    rng = np.random.default_rng(0)
    masks = [np.zeros(len(train), dtype=bool)]
    for share in (0.1, 0.25):
        mask = np.zeros(len(train), dtype=bool)
        mask[order[: int(share * len(train))]] = True
        masks.append(mask)
    for share in (0.3, 0.5, 0.7):
        masks.append(rng.random(len(train)) < share)
    _, validation = split_reference(ref, 0.5, 0)
    return masks, validation


def test_survivors_are_refitted_as_without_the_race_and_only_those_far_behind_stop(problem):
    train, ref, policy = problem
    masks, validation = proposals(train, ref, policy)
    options = AutoOptions(race_bound=1.0)  # a low bound, so that some re-fits stop
    raced, models, stopped = refit_proposals(policy, train, masks, validation, options)
    whole, whole_models, none_stopped = refit_proposals(
        policy, train, masks, validation, replace(options, race_bound=None))
    assert not any(none_stopped) and any(stopped) and not stopped[0]
    for i in range(len(masks)):
        if stopped[i]:
            assert models[i] is None
        else:
            np.testing.assert_array_equal(raced[i], whole[i])
    # Who stops is decided at the pause: the validation losses of re-fits RACE_ITER long.
    paused, _, _ = refit_proposals(policy, train, masks, validation,
                                   replace(options, race_bound=None, refit_max_iter=RACE_ITER))
    clusters = validation_clusters(validation)
    best = min(paused, key=np.mean)
    expect = [i > 0 and behind(loss, best, clusters) > 1.0 for i, loss in enumerate(paused)]
    assert stopped == expect
    for i in np.flatnonzero(stopped):
        np.testing.assert_array_equal(raced[i], paused[i])


def test_the_race_needs_a_longer_refit_than_its_pause(problem):
    train, ref, policy = problem
    masks, validation = proposals(train, ref, policy)
    options = AutoOptions(race_bound=1e-9, refit_max_iter=RACE_ITER)
    _, _, stopped = refit_proposals(policy, train, masks, validation, options)
    assert not any(stopped)


def test_the_race_leaves_autos_choice_and_scores_as_they_were(problem):
    train, ref, policy = problem
    raced = auto(policy, train, ref, AutoOptions(rounds=1), seed=0)
    whole = auto(policy, train, ref, AutoOptions(rounds=1, race_bound=None), seed=0)
    d, w = raced.diagnostics, whole.diagnostics
    assert d["refits_stopped_early"] > 0 and w["refits_stopped_early"] == 0
    assert (d["chosen"], d["alpha"]) == (w["chosen"], w["alpha"])
    np.testing.assert_array_equal(removal(raced.score, d["alpha"], None),
                                  removal(whole.score, w["alpha"], None))
    assert FOLD_MAX_ITER > RACE_ITER
    lines = "\n".join(_choice_lines(d))
    assert f"{d['refits_stopped_early']} re-fits stopped after {RACE_ITER} iterations" in lines
    assert "stopped after" not in "\n".join(_choice_lines(w))
    # The best named is a re-fit taken to the end, as without the race.
    def losses_line(diagnostics):
        return next(line for line in _choice_lines(diagnostics)
                    if line.startswith("  validation loss"))

    assert losses_line(d) == losses_line(w)
    # The teacher's frames set temporal's zero point, and clean says so when they move it.
    anchor, _ = split_reference(ref, AutoOptions().validation_share, 0)
    assert d["lag_shift"] == teacher_shift(policy, anchor)
    said = "temporal's zero point was raised by" in lines
    assert said == (d["lag_shift"] > 0)
    raised = "\n".join(_choice_lines({**d, "lag_shift": 1.5}))
    assert "temporal's zero point was raised by 1.50 to their 2.5 % quantile" in raised


def test_a_race_bound_must_be_positive():
    with pytest.raises(Exception, match="race_bound"):
        AutoOptions(race_bound=0.0)
