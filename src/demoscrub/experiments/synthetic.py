"""A small generated task with known misleading demonstrations, for tests and quick checks.

The task is a = tanh(W s) plus noise; a share of the training demonstrations is misleading: their
actions are swapped among themselves and shifted, so each shows a wrong action for its state. The
reference set is recorded by a more careful teacher (a fifth of the noise).
"""

from __future__ import annotations

import numpy as np

from demoscrub.data.demoset import DemoSet


def synthetic_sets(n_train=300, n_ref=100, d=4, k=3, bad_frac=0.1, noise=0.05, seed=0):
    """Returns (train, reference, rows of the misleading training demonstrations)."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(d, k)) / np.sqrt(d)

    def actions(states, sigma):
        return np.tanh(states @ w) + sigma * rng.normal(size=(len(states), k))

    s_tr = rng.normal(size=(n_train, d))
    a_tr = actions(s_tr, noise)
    bad = np.sort(rng.choice(n_train, int(bad_frac * n_train), replace=False))
    a_tr[bad] = a_tr[rng.permutation(bad)] + 0.8
    s_ref = rng.normal(size=(n_ref, d))
    train = DemoSet(s_tr, a_tr, ids=np.array([f"t{i}" for i in range(n_train)]),
                    episodes=np.arange(n_train) // 5, source="train")
    ref = DemoSet(s_ref, actions(s_ref, noise / 5), source="ref")
    return train, ref, bad
