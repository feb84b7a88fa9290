"""Exact Shapley values of training demonstrations for a k-nearest-neighbour policy.

The policy predicts, at a state x, the unweighted mean of the actions of the K training
demonstrations nearest to x. On one reference demonstration (x, y) with d action dimensions, the
utility of a training subset S is its negated mean squared action error,

    U(S) = -|| mean of the actions of the min(K, |S|) members of S nearest to x  -  y ||^2 / d,

and U(empty) = -|| mean training action - y ||^2 / d: with no demonstrations the policy is the
constant fitted to the training set. The values of all training demonstrations then sum to how
much better the k-NN policy predicts y than that constant does (efficiency), and each one's value
is its average marginal contribution U(S + n) - U(S) over all orders of joining.

Distances are Euclidean in a standardised state space: every state column is divided by its
standard deviation over the training set (a column without spread is left as it is), so the
units of the columns do not choose the neighbours. Ties in distance go to the lower row index.

The closed form (the recursion of Jia et al. 2019 for k-NN regression, derived here for several
outputs and the squared loss). Sort the training set nearest first, e_i = a_i - y. The values of
neighbours i and i + 1 differ only on coalitions S of the other N - 2 where fewer than K members
of S are nearer than i; there S + i and S + (i + 1) have the same top set but for that one member,
and with k' = min(K, |S| + 1) and E_S the sum of e over the others of the top set,

    U(S + i) - U(S + i+1) = -(||e_i||^2 - ||e_{i+1}||^2 + 2 E_S . (e_i - e_{i+1})) / (d k'^2).

Averaged over the coalitions this is linear in the e's, with weights that depend on N, K and ranks
only (:func:`_coefficients`), so every difference costs O(d) after prefix and suffix sums. The
farthest demonstration is in the top set only of coalitions smaller than K, whose expected squared
sums follow from the first two moments of sampling without replacement (:func:`_farthest`).
Cost per reference demonstration: O(N log N) for the sort, O(N d) for the values.
"""

from __future__ import annotations

import operator

import numpy as np

#: Reference demonstrations scored at once: memory is a few arrays of that many x N x d floats.
REFERENCE_BATCH = 32


def state_scale(train_states: np.ndarray) -> np.ndarray:
    """Per-column standard deviation of the training states; 1 for a column without spread."""
    spread = np.ptp(train_states, axis=0) > 0
    return np.where(spread, train_states.std(axis=0), 1.0)


def neighbour_order(points: np.ndarray, train: np.ndarray) -> np.ndarray:
    """[M, N] training rows by distance to each point, nearest first, ties by row (stable)."""
    squared = np.zeros((len(points), len(train)))
    for column in range(train.shape[1]):
        squared += (points[:, column, None] - train[None, :, column]) ** 2
    return np.argsort(squared, axis=1, kind="stable")


def _coefficients(n_train: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Weights of the neighbour recursion, from the coalition S of the n = N - 2 others of a
    pair (i, i + 1): its size uniform on 0..n, then its members uniform; k' = min(K, |S| + 1).

    ``swap[i - 1]`` = E[1{fewer than K of S nearer than rank i} / k'^2], i = 1..N-1.
    ``member[x]`` = E[1{j in S, at most K - 1 of a given x others, j among them, in S} / k'^2]:
    the weight of e_j in E_S, with x = i - 1 for j nearer than i and x = rank(j) - 2 for j
    farther than i + 1. Both split on |S| <= K - 2, where every member of S is in the top set.
    """
    n = n_train - 2
    small = np.arange(min(k - 2, n) + 1)  # sizes where k' = |S| + 1 < K
    drawn = small / n if n > 0 else np.zeros(len(small))  # P(j in S | |S|)
    rank = np.arange(1, n_train)
    swap = (
        (1 / (small + 1) ** 2).sum() + (np.minimum(k, rank) / rank * (n + 1) - len(small)) / k**2
    ) / (n + 1)
    x = np.arange(n_train - 1)
    q = np.minimum(k - 1, x)
    share = np.divide(q * (q + 1), 2.0 * x * (x + 1), out=np.zeros(len(x)), where=x > 0)
    member = ((drawn / (small + 1) ** 2).sum() + (share * (n + 1) - drawn.sum()) / k**2) / (n + 1)
    return swap, member


def _farthest(residuals: np.ndarray, squares: np.ndarray, k: int, empty: np.ndarray) -> np.ndarray:
    """[M] value of the farthest training demonstration: it joins the top set of a coalition
    only when fewer than K others came first."""
    n_train, d = residuals.shape[1:]
    last, last_square = residuals[:, -1], squares[:, -1]
    total = -last_square / d - empty
    others = n_train - 1
    if others:
        sums = residuals[:, :-1].sum(axis=1)
        sum_squares = squares[:, :-1].sum(axis=1)
        cross = np.einsum("md,md->m", sums, sums) - sum_squares
        toward = np.einsum("md,md->m", sums, last)
        for size in range(1, min(k - 1, others) + 1):
            pairs = size * (size - 1) / (others * (others - 1)) if others > 1 else 0.0
            square = size / others * sum_squares + pairs * cross  # E || sum of e over S ||^2
            joined = square + 2 * size / others * toward + last_square
            total += (square / size**2 - joined / (size + 1) ** 2) / d
    return total / n_train


def shapley_of_sorted(residuals: np.ndarray, k: int, empty: np.ndarray) -> np.ndarray:
    """[M, N] exact Shapley values for residuals e = action - y [M, N, d], each row of M sorted
    nearest first, and U(empty) [M]; in the same sorted order."""
    m, n_train, d = residuals.shape
    squares = np.einsum("mnd,mnd->mn", residuals, residuals)
    values = np.empty((m, n_train))
    values[:, -1] = _farthest(residuals, squares, k, empty)
    if n_train == 1:
        return values
    swap, member = _coefficients(n_train, k)
    # pull[:, i-1] = member[i-1] sum_{l<i} e_l + sum_{l>i+1} member[l-2] e_l, i = 1..N-1.
    pull = np.zeros((m, n_train - 1, d))
    np.cumsum(residuals[:, :-2], axis=1, out=pull[:, 1:])
    pull *= member[None, :, None]
    farther = member[None, 1:, None] * residuals[:, 2:]
    pull[:, :-1] += np.cumsum(farther[:, ::-1], axis=1)[:, ::-1]
    step = residuals[:, :-1] - residuals[:, 1:]
    difference = (
        -(swap * (squares[:, :-1] - squares[:, 1:]) + 2 * np.einsum("mnd,mnd->mn", pull, step)) / d
    )
    values[:, :-1] = values[:, -1:] + np.cumsum(difference[:, ::-1], axis=1)[:, ::-1]
    return values


def knn_shapley_values(
    train_states: np.ndarray,
    train_actions: np.ndarray,
    reference_states: np.ndarray,
    reference_actions: np.ndarray,
    *,
    k: int,
    batch_size: int = REFERENCE_BATCH,
) -> np.ndarray:
    """[N] each training demonstration's exact Shapley value for the K-NN policy, averaged over
    the reference demonstrations (module docstring); positive helpful, negative harmful."""
    arrays = [
        np.asarray(a, dtype=np.float64)
        for a in (train_states, train_actions, reference_states, reference_actions)
    ]
    train_states, train_actions, reference_states, reference_actions = arrays
    k = operator.index(k)
    if k < 1 or batch_size < 1:
        raise ValueError(f"k and batch_size must be positive, got {k} and {batch_size}")
    if not (
        all(a.ndim == 2 for a in arrays)
        and len(train_states) == len(train_actions) > 0
        and len(reference_states) == len(reference_actions) > 0
        and train_states.shape[1] == reference_states.shape[1]
        and train_actions.shape[1] == reference_actions.shape[1]
    ):
        raise ValueError(
            "expected non-empty 2-D states and actions, rows matched within each set and columns "
            f"across the sets; got shapes {[a.shape for a in arrays]}"
        )
    n_train, n_reference = len(train_states), len(reference_states)
    scale = state_scale(train_states)
    train_z, reference_z = train_states / scale, reference_states / scale
    constant = train_actions.mean(axis=0)
    total = np.zeros(n_train)
    for start in range(0, n_reference, batch_size):
        y = reference_actions[start : start + batch_size]
        order = neighbour_order(reference_z[start : start + batch_size], train_z)
        empty = -((constant - y) ** 2).mean(axis=1)
        values = shapley_of_sorted(train_actions[order] - y[:, None, :], k, empty)
        total += np.bincount(order.ravel(), weights=values.ravel(), minlength=n_train)
    return total / n_reference
