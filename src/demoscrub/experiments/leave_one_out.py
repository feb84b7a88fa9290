"""Ground truth for the influence approximation: the actual leave-one-out change of L_ref."""

from __future__ import annotations

import numpy as np
import torch

from demoscrub.data.demoset import DemoSet
from demoscrub.influence.functional import FlatPolicy
from demoscrub.policies.derivation import derive_policy
from demoscrub.policies.io import TrainedPolicy


def leave_one_out_changes(
    policy: TrainedPolicy, train: DemoSet, reference: DemoSet, rows, l2: float, **derive
) -> np.ndarray:
    """L_ref(theta_{-n}) - L_ref(theta_hat) for each n in ``rows``, by retraining without z_n.

    Each refit starts from theta_hat (Koh & Liang's warm start) with the standardisation kept, so
    only the removal changes the minimum; ``derive`` goes to :func:`derive_policy` (e.g. a tight
    ``grad_tol``). The policy is left at theta_hat.
    """
    flat = FlatPolicy(policy.module, l2=l2)
    theta_hat = flat.theta()
    ref_s, ref_a = torch.as_tensor(reference.states), torch.as_tensor(reference.actions)
    base = float(flat.losses(theta_hat, ref_s, ref_a).mean())
    changes = []
    for n in rows:
        keep = np.delete(np.arange(len(train)), n)
        flat.load(theta_hat)
        derive_policy(
            policy.module,
            train.states[keep],
            train.actions[keep],
            l2=l2,
            fit_normalisation=False,
            **derive,
        )
        changes.append(float(flat.losses(flat.theta(), ref_s, ref_a).mean()) - base)
    flat.load(theta_hat)
    return np.array(changes)
