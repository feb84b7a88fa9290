"""A derivation that watches held-out demonstrations stops at their lowest loss."""

from __future__ import annotations

import torch
from conftest import make_sets

from demoscrub.detectors.residual import demonstration_losses
from demoscrub.pipeline import fit_policy
from demoscrub.policies.derivation import LBFGS_CHUNK, PATIENCE, as_tensor, staged_derivation
from demoscrub.policies.fit import default_l2
from demoscrub.policies.models import make_policy


def test_the_policy_keeps_the_chunk_with_the_lowest_held_out_loss():
    train, ref, _ = make_sets(n_train=240, n_ref=80, bad_frac=0.3, seed=3)
    stopped, report = fit_policy(train, "mlp", seed=0, held_out=ref, max_iter=600,
                                 polish=False, precision=torch.float32)
    # The same derivation chunk by chunk, without stopping (paused between the optimiser's
    # calls, as tests/test_race.py checks is the uninterrupted derivation): the held-out losses.
    module = make_policy("mlp", train.state_dim, train.action_dim, seed=0)
    module.fit_normalisation(as_tensor(train.states), as_tensor(train.actions))
    steps = staged_derivation(module, train.states, train.actions, l2=default_l2("mlp"))
    losses = []
    for _ in range(600 // LBFGS_CHUNK):
        steps.advance(LBFGS_CHUNK)
        steps.load()
        losses.append(demonstration_losses(module, ref.states, ref.actions, 512).mean())
    # It stops PATIENCE chunks after the lowest so far (or at the budget), and keeps the lowest.
    best, waited = 0, 0
    for k in range(1, len(losses)):
        if waited == PATIENCE:
            break
        best, waited = (k, 0) if losses[k] < losses[best] else (best, waited + 1)
    assert report.iterations == (best + 1) * LBFGS_CHUNK
    got = demonstration_losses(stopped.module, ref.states, ref.actions, 512).mean()
    assert abs(got - losses[best]) <= 1e-12 * max(1.0, abs(got))
    assert abs(report.held_out_loss - got) <= 1e-5 * got  # computed in float64 from float32
    assert got <= min(losses[: best + 1 + PATIENCE])


def test_without_held_out_rows_nothing_stops_early():
    train, _, _ = make_sets(n_train=120, n_ref=40, bad_frac=0.1, seed=0)
    _, report = fit_policy(train, "mlp", seed=0, max_iter=200, polish=False,
                           precision=torch.float32)
    assert report.held_out_loss is None and report.iterations == 200
