"""The k-NN Shapley recursion of :mod:`demoscrub.valuation.knn_shapley` as two loops over the
neighbours of one reference demonstration, compiled by numba (the ``fast`` extra).

The vectorised path makes about 30 passes of N floats per reference demonstration over arrays
larger than the cache; these loops make two, and gather each training action from memory once.
The same sums in another order: the farther sums are accumulated from the far end instead of
taken as a total minus a prefix. Plain Python here; :func:`compiled` returns the numba versions,
or None where numba is not installed.
"""

from __future__ import annotations

import functools

import numpy as np


def forward(rows, y, actions, squares, sorted_actions, along, sorted_squares, g, others):
    """Nearest first: gather the actions of ``rows`` [N] from ``actions`` [N, d] into
    ``sorted_actions``, with their dot products with ``y`` (``along``), squared norms and g_q =
    E_q . e_q but for its ||y||^2 term; ``others`` [d] receives the sum of e over all but the
    farthest. Returns the sum of ||e||^2 over all but the farthest."""
    n, d = sorted_actions.shape
    yy = 0.0
    for c in range(d):
        yy += y[c] * y[c]
    nearer = np.zeros(d)  # the sum of the actions nearer than rank q
    nearer_along = 0.0
    sum_squares = 0.0
    for q in range(n):
        row = rows[q]
        with_nearer = 0.0
        with_y = 0.0
        for c in range(d):
            a = actions[row, c]
            sorted_actions[q, c] = a
            with_nearer += nearer[c] * a
            with_y += a * y[c]
        along[q] = with_y
        sorted_squares[q] = squares[row]
        g[q] = with_nearer - nearer_along - q * with_y
        if q < n - 1:
            for c in range(d):
                nearer[c] += sorted_actions[q, c]
            nearer_along += with_y
            sum_squares += squares[row] - 2 * with_y + yy
    for c in range(d):
        others[c] = nearer[c] - (n - 1) * y[c]
    return sum_squares


def backward(
    rows, value_last, sorted_actions, along, sorted_squares, g, swap, member, weight, farther, total
):
    """Farthest first: add every value to ``total`` [N] at its row (the last one, whose value is
    ``value_last``, included). The arrays are :func:`forward`'s and the recursion's weights."""
    n, d = sorted_actions.shape
    total[rows[n - 1]] += value_last
    far = np.zeros(d)  # sum_{l >= p+2} weight_l a_l
    far_along = 0.0  # sum_{l >= p+2} weight_l a_l . y
    suffix = 0.0
    for p in range(n - 2, -1, -1):
        suffix += swap[p] * (
            sorted_squares[p] - sorted_squares[p + 1] - 2 * (along[p] - along[p + 1])
        ) + 2 * member[p] * (g[p] - g[p + 1])
        next_one = 0.0
        toward_far = 0.0
        for c in range(d):
            next_one += sorted_actions[p, c] * sorted_actions[p + 1, c]
            toward_far += sorted_actions[p, c] * far[c]
        direct = 2 * member[p] * (next_one - along[p] - along[p + 1])
        direct += 2 * (toward_far - farther[p] * along[p] - far_along)
        total[rows[p]] += value_last - (suffix + direct) / d
        for c in range(d):
            far[c] += weight[p + 1] * sorted_actions[p + 1, c]
        far_along += weight[p + 1] * along[p + 1]


@functools.cache
def compiled():
    """(forward, backward) compiled without the interpreter lock, or None without numba."""
    try:
        import numba
    except ImportError:
        return None
    try:
        jit = numba.njit(nogil=True, cache=True)
        return jit(forward), jit(backward)
    except RuntimeError:  # no writable cache location: compile afresh in every process
        jit = numba.njit(nogil=True)
        return jit(forward), jit(backward)
