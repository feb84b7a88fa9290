"""k-NN Shapley values: the closed form is the Shapley value, and the detector finds gross errors.

The oracle is the definition: every training demonstration's marginal contribution to the
utility, averaged over all coalitions with the Shapley weights |S|! (N - |S| - 1)! / N!, with the
neighbours of each reference state ranked by standardised distance, ties to the lower row.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from conftest import make_sets
from sklearn.metrics import roc_auc_score
from sklearn.neighbors import KNeighborsRegressor

from demoscrub.cli.main import cli
from demoscrub.data.io import write_demoset
from demoscrub.detectors.registry import detect
from demoscrub.errors import DemoscrubError
from demoscrub.pipeline import fit_policy
from demoscrub.valuation import knn_passes, knn_shapley_values
from demoscrub.valuation.knn_shapley import neighbour_order

#: Both ways to the values: numba's two loops per reference demonstration and the vectorised one.
PATHS = pytest.mark.parametrize(
    "compiled",
    [
        pytest.param(
            True,
            id="compiled",
            marks=pytest.mark.skipif(
                knn_passes.compiled() is None, reason="numba (the fast extra) is not installed"
            ),
        ),
        pytest.param(False, id="vectorised"),
    ],
)


def utility(members, distance, actions, y, k, constant):
    """U(S) for one reference demonstration; U(empty) predicts the mean training action."""
    if not members:
        return -np.mean((constant - y) ** 2)
    nearest = sorted(members, key=lambda j: (distance[j], j))[:k]
    return -np.mean((actions[nearest].mean(axis=0) - y) ** 2)


def brute_force_shapley(states, actions, ref_states, ref_actions, k):
    """The Shapley values by enumerating every coalition, averaged over the reference set."""
    n = len(states)
    scale = states.std(axis=0)
    scale[np.ptp(states, axis=0) == 0] = 1.0
    constant = actions.mean(axis=0)
    values = np.zeros(n)
    for x, y in zip(ref_states, ref_actions, strict=True):
        distance = (((x - states) / scale) ** 2).sum(axis=1)
        for i in range(n):
            others = [j for j in range(n) if j != i]
            for size in range(n):
                weight = math.factorial(size) * math.factorial(n - size - 1) / math.factorial(n)
                for coalition in itertools.combinations(others, size):
                    members = list(coalition)
                    gain = utility(members + [i], distance, actions, y, k, constant) - utility(
                        members, distance, actions, y, k, constant
                    )
                    values[i] += weight * gain
    return values / len(ref_states)


def tied_set(n, d, seed):
    """n training demonstrations (2-D states, a third of them exact copies of another's state with
    a different action, so distances tie) and 3 reference demonstrations."""
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n, 2))
    copies = rng.choice(n, size=n // 3, replace=False)
    states[copies] = states[rng.integers(0, n, size=len(copies))]
    actions = rng.normal(size=(n, d))
    return states, actions, rng.normal(size=(3, 2)), rng.normal(size=(3, d))


@PATHS
@pytest.mark.parametrize("d", [1, 3])
@pytest.mark.parametrize("n", [1, 2, 3, 5, 8])
@pytest.mark.parametrize("k_of_n", ["1", "2", "3", "n", "n+2"])
def test_the_closed_form_is_the_shapley_value_of_the_definition(n, d, k_of_n, compiled):
    k = {"n": n, "n+2": n + 2}.get(k_of_n) or int(k_of_n)
    states, actions, ref_states, ref_actions = tied_set(n, d, seed=10 * n + d)
    # batch_size 2: the 3 reference demonstrations in two chunks.
    closed = knn_shapley_values(
        states, actions, ref_states, ref_actions, k=k, batch_size=2, compiled=compiled
    )
    exact = brute_force_shapley(states, actions, ref_states, ref_actions, k)
    np.testing.assert_allclose(closed, exact, rtol=0, atol=1e-10)


@PATHS
def test_ties_at_equal_distance_go_to_the_lower_row(compiled):
    """States -1 and +1 lie at the same distance from 0; the order of the rows decides which one
    the 1-NN policy takes, and the closed form follows the same rule."""
    states = np.array([[-1.0], [1.0], [2.0], [-2.0]])
    actions = np.array([[0.0], [3.0], [1.0], [-1.0]])
    ref_states, ref_actions = np.array([[0.0]]), np.array([[0.5]])
    by_row = []
    for rows in ([0, 1, 2, 3], [1, 0, 2, 3]):
        closed = knn_shapley_values(
            states[rows], actions[rows], ref_states, ref_actions, k=1, compiled=compiled
        )
        exact = brute_force_shapley(states[rows], actions[rows], ref_states, ref_actions, 1)
        np.testing.assert_allclose(closed, exact, rtol=0, atol=1e-12)
        by_row.append(closed[np.argsort(rows)])
    # The tied pair's values swap with their rows: the rule, not the data, picked the neighbour.
    assert by_row[0][0] != pytest.approx(by_row[1][0])


def test_neighbours_are_ranked_by_distance_then_row_however_many_tie():
    rng = np.random.default_rng(2)
    states = rng.integers(-2, 3, size=(300, 2)).astype(float)
    points = rng.integers(-2, 3, size=(4, 2)).astype(float)
    order = neighbour_order(points, states)
    for point, ranked in zip(points, order, strict=True):
        distance = ((point - states) ** 2).sum(axis=1)
        np.testing.assert_array_equal(ranked, np.lexsort((np.arange(300), distance)))


@PATHS
@pytest.mark.parametrize("k", [1, 5, 40])
def test_values_sum_to_the_full_set_utility_minus_the_empty_one(k, compiled):
    """Efficiency, on a set too large to enumerate: the sum is how much better the k-NN policy
    predicts the reference actions than the mean training action does (mean over the set)."""
    rng = np.random.default_rng(k)
    units = np.array([1.0, 10.0, 0.1, 1.0])
    states, actions = rng.normal(size=(200, 4)) * units, rng.normal(size=(200, 3))
    ref_states, ref_actions = rng.normal(size=(50, 4)) * units, rng.normal(size=(50, 3))
    values = knn_shapley_values(states, actions, ref_states, ref_actions, k=k, compiled=compiled)
    scale = states.std(axis=0)
    knn = KNeighborsRegressor(n_neighbors=k).fit(states / scale, actions)
    full = -np.mean((knn.predict(ref_states / scale) - ref_actions) ** 2, axis=1).mean()
    empty = -np.mean((actions.mean(axis=0) - ref_actions) ** 2, axis=1).mean()
    assert values.sum() == pytest.approx(full - empty, rel=1e-10)


def test_a_duplicated_demonstration_gets_the_same_value_as_its_copy():
    rng = np.random.default_rng(3)
    states, actions = rng.normal(size=(60, 3)), rng.normal(size=(60, 2))
    states[41], actions[41] = states[7], actions[7]
    values = knn_shapley_values(
        states, actions, rng.normal(size=(20, 3)), rng.normal(size=(20, 2)), k=3
    )
    assert values[7] == pytest.approx(values[41], abs=1e-12)
    assert np.sum(np.isclose(values, values[7], rtol=0, atol=1e-12)) == 2


def test_a_grossly_wrong_action_gets_the_most_negative_value():
    rng = np.random.default_rng(0)
    states = np.sort(rng.uniform(0, 1, size=(50, 1)), axis=0)
    actions = np.sin(2 * np.pi * states) + 0.05 * rng.normal(size=(50, 1))
    actions[23] += 5.0
    ref_states = np.linspace(0, 1, 40)[:, None]
    values = knn_shapley_values(states, actions, ref_states, np.sin(2 * np.pi * ref_states), k=3)
    assert np.argmin(values) == 23 and values[23] < 0
    assert np.median(values) > 0


@PATHS
def test_chunks_units_and_constant_columns_do_not_change_the_values(compiled):
    """Reference chunks only bound memory; standardised distances ignore each column's unit; a
    state column without spread is left as it is (no division by zero)."""
    rng = np.random.default_rng(5)
    states, actions = rng.normal(size=(80, 3)), rng.normal(size=(80, 2))
    ref_states, ref_actions = rng.normal(size=(30, 3)), rng.normal(size=(30, 2))
    base = knn_shapley_values(
        states, actions, ref_states, ref_actions, k=4, batch_size=1, compiled=compiled
    )
    chunked = knn_shapley_values(
        states, actions, ref_states, ref_actions, k=4, batch_size=7, compiled=compiled
    )
    np.testing.assert_allclose(chunked, base, rtol=0, atol=1e-14)
    units, constant = np.array([1000.0, 1.0, 0.001]), np.full((80, 1), 2.0)
    rescaled = knn_shapley_values(
        np.hstack([states * units, constant]),
        actions,
        np.hstack([ref_states * units, constant[:30] + 1]),
        ref_actions,
        k=4,
        compiled=compiled,
    )
    np.testing.assert_allclose(rescaled, base, rtol=0, atol=1e-12)


@pytest.mark.skipif(knn_passes.compiled() is None, reason="numba (the fast extra) is not installed")
@pytest.mark.parametrize("k", [1, 5, 60])
def test_the_compiled_loops_give_the_vectorised_values_on_a_large_tied_set(k):
    """The two paths sum the same terms in different orders: on 2,000 demonstrations, a tenth of
    them copies of another's state, they agree to rounding, on every thread count."""
    rng = np.random.default_rng(k)
    states, actions = rng.normal(size=(2000, 5)), rng.normal(size=(2000, 4))
    copies = rng.choice(2000, size=200, replace=False)
    states[copies] = states[rng.integers(0, 2000, size=200)]
    ref_states, ref_actions = rng.normal(size=(37, 5)), rng.normal(size=(37, 4))
    vectorised = knn_shapley_values(states, actions, ref_states, ref_actions, k=k, compiled=False)
    scale = np.abs(vectorised).max()
    for workers in (1, 3):
        loops = knn_shapley_values(
            states, actions, ref_states, ref_actions, k=k, compiled=True, workers=workers
        )
        np.testing.assert_allclose(loops, vectorised, rtol=0, atol=1e-12 * scale)


def test_asking_for_the_compiled_loops_without_numba_names_the_extra(monkeypatch):
    monkeypatch.setattr(knn_passes, "compiled", lambda: None)
    with pytest.raises(ImportError, match=r"demoscrub\[fast\]"):
        knn_shapley_values(
            np.zeros((3, 1)),
            np.zeros((3, 1)),
            np.zeros((1, 1)),
            np.zeros((1, 1)),
            k=1,
            compiled=True,
        )
    # Left to choose, it takes the vectorised recursion.
    assert knn_shapley_values(
        np.arange(3.0)[:, None], np.arange(3.0)[:, None], np.ones((1, 1)), np.ones((1, 1)), k=1
    ).shape == (3,)


def test_shapes_that_do_not_match_are_refused():
    with pytest.raises(ValueError, match="got shapes"):
        knn_shapley_values(
            np.zeros((4, 2)), np.zeros((3, 1)), np.zeros((2, 2)), np.zeros((2, 1)), k=2
        )


@pytest.fixture(scope="module")
def misled():
    train, ref, bad = make_sets(n_train=240, bad_frac=0.1, seed=6)
    policy, _ = fit_policy(train, "linear")
    return policy, train, ref, np.isin(np.arange(len(train)), bad)


def test_the_registered_detector_finds_planted_gross_errors(misled):
    policy, train, ref, misleading = misled
    result = detect("knn-shapley", policy, train, ref)
    assert roc_auc_score(misleading, -result.score) > 0.95
    assert result.diagnostics["detector"] == "knn-shapley" and result.diagnostics["k"] == 5
    assert result.diagnostics["n_negative"] == int((result.score < 0).sum())
    assert result.diagnostics["seconds"]["total"] >= 0
    # The policy plays no part: the valuation is of a k-NN policy on the same data.
    np.testing.assert_array_equal(detect("knn-shapley", None, train, ref).score, result.score)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"k": 0}, "k must be positive"),
        ({"batch_size": -1}, "batch_size must be positive"),
        ({"damping": 1e-3}, "has no option 'damping'"),
    ],
)
def test_detector_options_are_validated(misled, options, message):
    policy, train, ref, _ = misled
    with pytest.raises(DemoscrubError, match=message):
        detect("knn-shapley", policy, train, ref, **options)


def test_the_command_line_writes_knn_shapley_scores(tmp_path):
    train, ref, bad = make_sets(n_train=200, n_ref=80, bad_frac=0.1, seed=2)
    write_demoset(train, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")
    result = CliRunner().invoke(
        cli,
        [
            "influence",
            str(tmp_path / "train.csv"),
            str(tmp_path / "ref.csv"),
            "--policy",
            "linear",
            "--detector",
            "knn-shapley",
            "--out",
            str(tmp_path / "scores.csv"),
            "-q",
        ],
    )
    assert result.exit_code == 0, result.output
    frame = pd.read_csv(tmp_path / "scores.csv")
    assert len(frame) == 200 and (frame["negative"] == (frame["score"] < 0)).all()
    assert roc_auc_score(np.isin(frame["row"], bad), -frame["score"]) > 0.95


def test_neighbours_on_the_command_line_is_the_k_of_the_valued_policy(tmp_path):
    train, ref, _ = make_sets(n_train=120, n_ref=40, bad_frac=0.1, seed=3)
    write_demoset(train, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")

    def influence(*extra):
        out = tmp_path / f"scores{len(extra)}{'-'.join(extra)}.csv"
        args = [
            "influence",
            str(tmp_path / "train.csv"),
            str(tmp_path / "ref.csv"),
            "--policy",
            "linear",
            "--out",
            str(out),
            "-q",
            *extra,
        ]
        return CliRunner().invoke(cli, args), out

    result, out = influence("--detector", "knn-shapley", "--neighbours", "1")
    assert result.exit_code == 0, result.output
    policy, _ = fit_policy(train, "linear")
    expected = detect("knn-shapley", policy, train, ref, k=1).score
    np.testing.assert_allclose(pd.read_csv(out)["score"], expected, rtol=0, atol=1e-12)
    assert not np.allclose(expected, detect("knn-shapley", policy, train, ref).score)
    refused, out = influence("--detector", "residual", "--neighbours", "3")
    assert refused.exit_code == 2
    assert refused.output.strip().splitlines() == [
        "demoscrub: error: --neighbours does not apply to --detector residual"
    ]
    assert not out.exists()


def test_without_a_writable_cache_the_loops_are_compiled_afresh(monkeypatch):
    numba = pytest.importorskip("numba")
    real = numba.njit

    def njit(*args, cache=False, **options):
        if cache:
            raise RuntimeError("cannot cache function: no locator available for file")
        return real(*args, **options)

    monkeypatch.setattr(numba, "njit", njit)
    passes = knn_passes.compiled.__wrapped__()
    monkeypatch.setattr(knn_passes, "compiled", lambda: passes)
    states, actions, ref_states, ref_actions = tied_set(8, 3, seed=1)
    loops = knn_shapley_values(states, actions, ref_states, ref_actions, k=2, compiled=True)
    vectorised = knn_shapley_values(states, actions, ref_states, ref_actions, k=2, compiled=False)
    np.testing.assert_allclose(loops, vectorised, rtol=0, atol=1e-14)
