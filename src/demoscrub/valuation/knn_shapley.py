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

Computation (:func:`knn_shapley_values`), streamed over the reference demonstrations so that
memory is O(N + M), never N x M. Squared distances come from one matrix product per batch of
references, ||t||^2 - 2 t . x + ||x||^2 (clipped at 0; identical training states share one
distance, so exact copies tie). Each row is ordered by a single sort of 64-bit keys that hold the
distance's leading bits and the row index in the trailing ones: equal keys cannot occur, the index
breaks exact ties, and the rare neighbours whose distances differ only in the dropped bits are
re-sorted by their full distance. The sums over coalitions telescope
(:func:`_sorted_values`): sum_{q >= p} F_q . (e_q - e_{q+1}) = e_p . F_p - sum_{q > p} w_q e_q .
e_{q+1} for the weighted farther sums F, and E_q . (e_q - e_{q+1}) = g_q - g_{q+1} + e_q . e_{q+1}
with g_q = E_q . e_q, so one prefix sum of the sorted actions and one of the weighted actions,
four dot products along the order and one scalar suffix sum give every value, with y entering
only through scalars. With numba installed (the ``fast`` extra) the same sums run as two compiled
loops per reference demonstration instead (:mod:`~demoscrub.valuation.knn_passes`), 2-4x faster.
:func:`shapley_of_sorted` is the recursion term by term, for checking.
"""

from __future__ import annotations

import operator
import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from demoscrub.valuation import knn_passes

#: Reference demonstrations whose distances are computed and sorted at once: memory is a few
#: arrays of that many x N floats (the values are then computed one reference at a time).
REFERENCE_BATCH = 16
#: Threads by default: the batches share nothing but the inputs and numpy releases the GIL.
MAX_WORKERS = 4


def state_scale(train_states: np.ndarray) -> np.ndarray:
    """Per-column standard deviation of the training states; 1 for a column without spread."""
    spread = np.ptp(train_states, axis=0) > 0
    return np.where(spread, train_states.std(axis=0), 1.0)


class _Distances:
    """Squared Euclidean distances from points to fixed training states, one matrix product per
    batch; identical training states are computed once, so their distances are equal bit for
    bit whatever the product's rounding."""

    def __init__(self, train: np.ndarray):
        unique, inverse = np.unique(train, axis=0, return_inverse=True)
        copies = len(unique) < len(train)
        self.inverse = inverse.ravel() if copies else None
        self.train = np.ascontiguousarray(unique if copies else train)
        self.norms = np.einsum("nc,nc->n", self.train, self.train)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        squared = points @ self.train.T
        squared *= -2.0
        squared += self.norms
        squared += np.einsum("mc,mc->m", points, points)[:, None]
        np.maximum(squared, 0.0, out=squared)
        return squared if self.inverse is None else squared[:, self.inverse]


def _order(squared: np.ndarray) -> np.ndarray:
    """[M, N] rows of each distance row (non-negative; values over 1e300 are capped in place),
    nearest first, ties by row.

    One sort of packed keys: the distance's bits with the trailing ``bits`` replaced by the row
    (a uint64 order, read as positive finite float64 after moving every exponent up by one so
    that none is subnormal). Keys never tie; rows whose distances differ only in the dropped
    bits come out by row and are re-sorted by full distance."""
    m, n = squared.shape
    bits = max(1, (n - 1).bit_length())
    low = np.uint64((1 << bits) - 1)
    keys = np.minimum(squared, 1e300, out=squared).view(np.uint64) & ~low
    keys |= np.arange(n, dtype=np.uint64)
    keys += np.uint64(1 << 52)
    keys = np.sort(keys.view(np.float64), axis=1).view(np.uint64)
    same = ((keys[:, 1:] ^ keys[:, :-1]) >> np.uint64(bits)) == 0
    order = (keys & low).astype(np.intp)
    for row, at in zip(*np.nonzero(same), strict=True):
        start, stop = at, at + 2
        while start > 0 and same[row, start - 1]:
            start -= 1
        while stop < n and same[row, stop - 1]:
            stop += 1
        rows = np.sort(order[row, start:stop])  # the run, by row; then stably by distance
        order[row, start:stop] = rows[np.argsort(squared[row, rows], kind="stable")]
    return order


def neighbour_order(points: np.ndarray, train: np.ndarray) -> np.ndarray:
    """[M, N] training rows by distance to each point, nearest first, ties by row."""
    points, train = np.asarray(points, np.float64), np.asarray(train, np.float64)
    return _order(_Distances(train)(points))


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


def _farthest(
    sums: np.ndarray,
    sum_squares: float,
    last: np.ndarray,
    last_square: float,
    n_train: int,
    k: int,
    empty: float,
) -> float:
    """Value of the farthest training demonstration: it joins the top set of a coalition only
    when fewer than K others came first. ``sums`` and ``sum_squares``: of e and ||e||^2 over the
    others; ``last``: its own e."""
    d = len(last)
    total = -last_square / d - empty
    others = n_train - 1
    if others:
        cross = sums @ sums - sum_squares
        toward = sums @ last
        for size in range(1, min(k - 1, others) + 1):
            pairs = size * (size - 1) / (others * (others - 1)) if others > 1 else 0.0
            square = size / others * sum_squares + pairs * cross  # E || sum of e over S ||^2
            joined = square + 2 * size / others * toward + last_square
            total += (square / size**2 - joined / (size + 1) ** 2) / d
    return total / n_train


class _Weights:
    """The data-free arrays of the recursion for N training demonstrations and K, once."""

    def __init__(self, n_train: int, k: int):
        self.k = k
        self.swap, self.member = _coefficients(n_train, k)
        # weight[l] = member[l - 1], the weight of e_l in the farther sums; weight[0] unused.
        self.weight = np.concatenate([[0.0], self.member])
        self.twice_member = 2 * self.member
        # farther[p] = sum_{l >= p+2} weight_l, p = 0..N-2.
        self.farther = np.append(np.cumsum(self.weight[::-1])[::-1][2:], 0.0)[: n_train - 1]
        self.ranks = np.arange(1, n_train + 1, dtype=np.float64)


def _sorted_values(
    actions: np.ndarray,
    squares: np.ndarray,
    along: np.ndarray,
    y: np.ndarray,
    w: _Weights,
    empty: float,
    work: np.ndarray,
) -> np.ndarray:
    """[N] values, nearest first, for one reference demonstration (module docstring).

    ``actions`` [d, N]: the training actions in that order; ``squares`` [N]: their squared
    norms; ``along`` [N]: their dot products with the reference action ``y`` [d]; ``work``
    [d, N] complex: scratch. With e = a - y, the terms in y are scalars, and those in ||y||^2
    cancel: the weights of the recursion sum to zero against it."""
    d, n = actions.shape
    yy = y @ y
    s = squares - 2 * along + yy  # ||e||^2
    # One complex prefix sum: real P_q = sum_{l <= q} a_l, imaginary Q_q = sum weight_l a_l.
    work.real = actions
    np.multiply(actions, w.weight, out=work.imag)
    np.cumsum(work, axis=1, out=work)
    pref, weighted = work.real, work.imag
    along_sums = np.cumsum(along)  # y . P_q
    others_sum = pref[:, -1] - actions[:, -1] - (n - 1) * y  # sum of e but the farthest's
    value_last = _farthest(others_sum, s[:-1].sum(), actions[:, -1] - y, s[-1], n, w.k, empty)
    values = np.empty(n)
    values[-1] = value_last
    if n == 1:
        return values
    # g_q = E_q . e_q (E_q: the sum of e over the nearer ones) but for its ||y||^2 term.
    g = np.einsum("dn,dn->n", pref, actions)
    g -= along_sums
    g -= (w.ranks - 2) * along
    g -= squares
    # The recursion's differences, summed from the far end.
    steps = squares[:-1] - squares[1:]
    steps -= 2 * (along[:-1] - along[1:])
    steps *= w.swap
    steps += w.twice_member * (g[:-1] - g[1:])
    suffix = np.cumsum(steps[::-1])[::-1]
    # 2 m_p e_p . e_{p+1} and 2 e_p . F_p, F_p = sum_{l >= p+2} weight_l e_l, but for ||y||^2.
    near = actions[:, :-1]
    direct = np.einsum("dn,dn->n", near, actions[:, 1:])
    direct -= along[:-1]
    direct -= along[1:]
    direct *= w.twice_member
    weighted_along = np.cumsum(w.weight * along)
    far = np.einsum("d,dn->n", weighted[:, -1], near)  # not BLAS: a matrix-vector call costs more
    far -= np.einsum("dn,dn->n", near, weighted[:, 1:])
    far -= w.farther * along[:-1]
    far -= weighted_along[-1]
    far += weighted_along[1:]
    direct += 2 * far
    suffix += direct
    suffix *= -1 / d
    values[:-1] = suffix
    values[:-1] += value_last
    return values


def shapley_of_sorted(residuals: np.ndarray, k: int, empty: np.ndarray) -> np.ndarray:
    """[M, N] exact Shapley values for residuals e = action - y [M, N, d], each row of M sorted
    nearest first, and U(empty) [M]; in the same sorted order. The recursion term by term, with
    [M, N, d] arrays: the check on :func:`knn_shapley_values`, not its path."""
    m, n_train, d = residuals.shape
    squares = np.einsum("mnd,mnd->mn", residuals, residuals)
    values = np.empty((m, n_train))
    for row in range(m):
        values[row, -1] = _farthest(
            residuals[row, :-1].sum(axis=0),
            squares[row, :-1].sum(),
            residuals[row, -1],
            squares[row, -1],
            n_train,
            k,
            empty[row],
        )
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


def _batch_by_passes(
    passes,
    order: np.ndarray,
    y_batch: np.ndarray,
    actions: np.ndarray,
    squares: np.ndarray,
    w: _Weights,
) -> np.ndarray:
    """The sum of the values over reference demonstrations ``y_batch`` [B, d] with neighbours
    ``order`` [B, N], by training row, through the compiled loops (``actions`` [N, d])."""
    forward, backward = passes
    n, d = actions.shape
    sorted_actions, others = np.empty((n, d)), np.empty(d)
    along, sorted_squares, g = np.empty(n), np.empty(n), np.empty(n)
    total = np.zeros(n)
    for y, rows in zip(y_batch, order, strict=True):
        y = np.ascontiguousarray(y)
        sum_squares = forward(
            rows, y, actions, squares, sorted_actions, along, sorted_squares, g, others
        )
        yy = y @ y
        last = sorted_actions[-1] - y
        value_last = _farthest(
            others, sum_squares, last, sorted_squares[-1] - 2 * along[-1] + yy, n, w.k, -yy / d
        )
        backward(
            rows,
            value_last,
            sorted_actions,
            along,
            sorted_squares,
            g,
            w.swap,
            w.member,
            w.weight,
            w.farther,
            total,
        )
    return total


def knn_shapley_values(
    train_states: np.ndarray,
    train_actions: np.ndarray,
    reference_states: np.ndarray,
    reference_actions: np.ndarray,
    *,
    k: int,
    batch_size: int = REFERENCE_BATCH,
    workers: int | None = None,
    compiled: bool | None = None,
) -> np.ndarray:
    """[N] each training demonstration's exact Shapley value for the K-NN policy, averaged over
    the reference demonstrations (module docstring); positive helpful, negative harmful.

    Batches of ``batch_size`` reference demonstrations run on ``workers`` threads (default: the
    CPU count, at most :data:`MAX_WORKERS`); their sums are added in batch order, so the result
    does not depend on ``workers``. Memory O((N + M) + workers x batch_size x N), never N x M.
    ``compiled``: the values by numba's two loops per reference demonstration
    (:mod:`~demoscrub.valuation.knn_passes`, the ``fast`` extra) or by the vectorised recursion;
    None takes the loops where numba is installed. The two agree to rounding."""
    arrays = [
        np.asarray(a, dtype=np.float64)
        for a in (train_states, train_actions, reference_states, reference_actions)
    ]
    train_states, train_actions, reference_states, reference_actions = arrays
    k = operator.index(k)
    workers = min(os.cpu_count() or 1, MAX_WORKERS) if workers is None else workers
    if k < 1 or batch_size < 1 or workers < 1:
        raise ValueError(
            f"k, batch_size and workers must be positive, got {k}, {batch_size} and {workers}"
        )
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
    passes = knn_passes.compiled() if compiled is not False else None
    if compiled and passes is None:
        raise ImportError("compiled k-NN Shapley values need numba: pip install 'demoscrub[fast]'")
    n_train, n_reference = len(train_states), len(reference_states)
    scale = state_scale(train_states)
    distances = _Distances(train_states / scale)
    reference_z = reference_states / scale
    # Actions about the training mean: U(empty) is then -||y||^2 / d, and the sums stay small.
    constant = train_actions.mean(axis=0)
    centred = train_actions - constant
    targets = reference_actions - constant
    squares = np.einsum("nd,nd->n", centred, centred)
    weights = _Weights(n_train, k)
    actions = None if passes is not None else np.ascontiguousarray(centred.T)  # [d, N]

    def batch(start: int) -> np.ndarray:
        """The sum of the values over one batch of reference demonstrations, by training row."""
        y_batch = targets[start : start + batch_size]
        order = _order(distances(reference_z[start : start + batch_size]))
        if passes is not None:
            return _batch_by_passes(passes, order, y_batch, centred, squares, weights)
        along_batch = y_batch @ actions  # [B, N] a . y, by training row
        sorted_actions = np.empty_like(actions)
        work = np.empty(actions.shape, dtype=np.complex128)
        total = np.zeros(n_train)
        for y, rows, along in zip(y_batch, order, along_batch, strict=True):
            for column, out in zip(actions, sorted_actions, strict=True):
                np.take(column, rows, out=out)
            values = _sorted_values(
                sorted_actions, squares[rows], along[rows], y, weights, -(y @ y) / len(y), work
            )
            total[rows] += values
        return total

    starts = range(0, n_reference, batch_size)
    total = np.zeros(n_train)
    if workers == 1 or len(starts) == 1:
        for start in starts:
            total += batch(start)
        return total / n_reference
    with ThreadPoolExecutor(workers) as pool:
        pending: deque = deque()
        for start in starts:
            pending.append(pool.submit(batch, start))
            if len(pending) > workers:
                total += pending.popleft().result()
        while pending:
            total += pending.popleft().result()
    return total / n_reference
