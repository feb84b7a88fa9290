"""Independent fits side by side: the same results in the same order, whatever the workers."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch
from conftest import make_sets

from demoscrub.detectors.registry import detect
from demoscrub.fits import fit_all
from demoscrub.pipeline import fit_policy


def test_results_come_back_in_the_order_of_the_items_and_each_fit_once():
    seen, done = [], []
    lock = threading.Lock()

    def fit(item):
        with lock:
            seen.append(item)
        return item * item

    assert fit_all(fit, range(20), workers=4, done=lambda: done.append(1)) == [
        i * i for i in range(20)
    ]
    assert sorted(seen) == list(range(20)) and len(done) == 20


def test_several_workers_run_at_once_with_one_torch_thread_each():
    """Two fits wait for each other: with one worker this would never finish."""
    barrier = threading.Barrier(2, timeout=10)
    before = torch.get_num_threads()

    def fit(_):
        barrier.wait()
        return torch.get_num_threads()

    assert fit_all(fit, [0, 1], workers=2) == [1, 1]
    assert torch.get_num_threads() == before


def test_workers_must_be_positive():
    with pytest.raises(ValueError, match="workers must be positive"):
        fit_all(abs, [1], workers=0)


@pytest.mark.parametrize("detector", ["cv-residual", "auto"])
def test_the_detectors_scores_do_not_depend_on_how_many_refits_run_at_once(detector):
    train, ref, _ = make_sets(n_train=160, bad_frac=0.1, seed=4)
    policy, _ = fit_policy(train, "mlp", seed=0)
    one = detect(detector, policy, train, ref, seed=3, workers=1)
    three = detect(detector, policy, train, ref, seed=3, workers=3)
    np.testing.assert_array_equal(one.score, three.score)
    if detector == "auto":
        assert one.diagnostics["candidates"] == three.diagnostics["candidates"]
