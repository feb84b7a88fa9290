"""The default detector chooses the candidate and how much to remove on a held-out part of the
reference set, and removes as little as that evidence allows."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import make_sets

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.residual import demonstration_losses
from demoscrub.detectors.select import (
    AutoOptions,
    auto,
    candidate_scores,
    choose,
    choose_confirmed,
    choose_gated,
    comparison_error,
    criterion_knee,
    criterion_losses,
    lottery_variance,
    placebo_masks,
    put_back_rows,
    significance_bound,
    split_reference,
    standard_error,
)
from demoscrub.errors import DemoscrubError
from demoscrub.handling import algorithm1
from demoscrub.pipeline import clean, fit_policy


def test_the_reference_split_is_by_whole_episodes_disjoint_and_seeded():
    train, _, _ = make_sets(n_train=200, seed=3)
    anchor, validation = split_reference(train, 0.5, seed=4)
    assert set(anchor.episodes) & set(validation.episodes) == set()
    assert len(anchor) + len(validation) == len(train)
    again, _ = split_reference(train, 0.5, seed=4)
    np.testing.assert_array_equal(anchor.ids, again.ids)


def test_choose_takes_the_fewest_removals_within_one_standard_error_of_the_best():
    rng = np.random.default_rng(0)
    base = rng.uniform(1.0, 2.0, size=200)
    losses = {
        (): base + 0.5,                         # removing nothing: clearly worse
        (1,): base + 0.001 * rng.normal(size=200),  # as good as the best, one removal
        (1, 2, 3): base,                        # the best, three removals
    }
    removed = {(): 0, (1,): 1, (1, 2, 3): 3}
    assert choose(losses, removed) == (1,)
    losses[(1,)] = base + 0.2
    assert choose(losses, removed) == (1, 2, 3)


def test_the_standard_error_is_clustered_by_validation_episode():
    rng = np.random.default_rng(1)
    difference = rng.normal(size=60)
    rows = difference.std(ddof=1) / np.sqrt(60)
    # One row per cluster: the cluster-robust error is exactly the row-level one.
    assert np.isclose(standard_error(difference, np.arange(60)), rows)
    assert standard_error(difference, None) == rows
    # Clusters whose rows err together: the error is that of the cluster means, not sqrt(rows).
    shared = np.repeat(rng.normal(size=6), 10)
    clusters = np.repeat(np.arange(6), 10)
    means = shared.reshape(6, 10).mean(axis=1)
    assert np.isclose(standard_error(shared, clusters), means.std(ddof=1) / np.sqrt(6))
    assert standard_error(shared, clusters) > 2 * standard_error(shared, None)


def test_a_choice_within_the_clustered_error_removes_less():
    """Removing 3 looks better row by row, but its gain is one cluster's: within the clustered
    error, the smaller removal is chosen."""
    base = np.ones(40)
    gain = np.zeros(40)
    gain[:10] = 0.5  # all of the gain in one validation episode
    losses = {(): base, (1, 2, 3): base - gain}
    removed = {(): 0, (1, 2, 3): 3}
    assert choose(losses, removed) == (1, 2, 3)
    assert choose(losses, removed, np.repeat(np.arange(4), 10)) == ()


def small_linear_task(bad_episodes=(2, 7), seed=0):
    """The simplest real case: 12 episodes of 30 frames, 6-D state, the action a linear map of the
    state plus noise; two training episodes have large random actions."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(6, 6))
    states = rng.normal(size=(360, 6))
    actions = states @ w + 0.01 * rng.normal(size=(360, 6))
    episodes = np.repeat(np.arange(12), 30)
    garbage = np.isin(episodes, bad_episodes)
    actions[garbage] = rng.normal(0.0, 10.0, size=(garbage.sum(), 6))
    demos = DemoSet(states, actions, ids=np.arange(360).astype(str), episodes=episodes)
    train, ref = demos.subset(episodes < 10), demos.subset(episodes >= 10)
    train.layout = ref.layout = "lerobot"
    return train, ref


def test_gross_errors_on_a_small_set_are_found_with_the_default_mlp():
    """An MLP memorises the two garbage episodes (in-sample they fit as well as the clean ones);
    the default must still remove exactly them."""
    train, ref = small_linear_task()
    outcome = clean(train, ref, "mlp", seed=0)
    removed = sorted(set(train.episodes[~outcome.kept_rows].tolist()))
    assert removed == [2, 7], outcome.scores.diagnostics["chosen"]


def test_a_clean_set_loses_almost_nothing():
    """On this Gaussian set the squared criterion removes nothing; the log one (the default)
    removes 3 of the 300 rows, from the tail of the noise."""
    train, ref, _ = make_sets(n_train=300, n_ref=120, bad_frac=0.0, seed=5)
    squared = clean(train, ref, "linear", seed=1, detector_options={"criterion": "squared"})
    assert (~squared.kept_rows).mean() < 0.01
    assert (~clean(train, ref, "linear", seed=1).kept_rows).mean() <= 0.01


def test_misleading_demonstrations_are_removed_and_few_others():
    train, ref, bad = make_sets(n_train=300, n_ref=120, bad_frac=0.1, seed=6)
    outcome = clean(train, ref, "mlp", seed=2)
    removed = np.flatnonzero(~outcome.kept_rows)
    hits = np.isin(removed, bad).sum()
    assert hits / len(bad) >= 0.9 and hits / len(removed) >= 0.7


def test_the_choice_is_reproducible_and_reported():
    train, ref, _ = make_sets(n_train=200, n_ref=80, seed=7)
    policy, _ = fit_policy(train, "linear")
    one, two = (auto(policy, train, ref, seed=3) for _ in range(2))
    np.testing.assert_array_equal(one.score, two.score)
    d = one.diagnostics
    assert d["chosen"] in {c["detector"] for c in d["candidates"]} | {"residual"}
    assert {"alpha", "n_validation", "refits", "candidates"} <= set(d)
    assert any(c["detector"] == "none" for c in d["candidates"])


def test_too_small_a_reference_set_falls_back_to_cv_residual_with_a_warning():
    from demoscrub.detectors.crossval import cv_residual

    train, ref, _ = make_sets(n_train=100, n_ref=12, seed=8)
    policy, _ = fit_policy(train, "linear")
    scores = auto(policy, train, ref, seed=1)
    np.testing.assert_array_equal(scores.score, cv_residual(policy, train, ref, seed=1).score)
    assert scores.diagnostics["alpha"] == 0.10
    assert "too few" in scores.diagnostics["warnings"][0]


def test_a_reference_set_of_one_episode_is_split_by_rows():
    _, ref, _ = make_sets(n_train=50, n_ref=40, seed=9)
    one = DemoSet(ref.states, ref.actions, episodes=np.zeros(len(ref), dtype=int))
    anchor, validation = split_reference(one, 0.5, seed=0)
    assert len(anchor) == len(validation) == 20


def test_when_nothing_earns_removal_the_rows_are_ranked_by_the_held_out_residual():
    train, ref, _ = make_sets(n_train=300, n_ref=120, bad_frac=0.0, seed=5)
    policy, _ = fit_policy(train, "linear")
    options = AutoOptions(criterion="squared")  # by which nothing earns removal on this set
    scores = auto(policy, train, ref, options, seed=1)
    d = scores.diagnostics
    assert d["chosen"] == "none" and d["n_removed_chosen"] == 0
    assert d["scored_by"] == "cv-residual"
    anchor, validation = split_reference(ref, options.validation_share, seed=1)
    expected = candidate_scores(policy, train, anchor, options, seed=1, quiet=True,
                                validation=validation)
    np.testing.assert_array_equal(scores.score, expected["cv-residual"])
    assert d["tolerance_scale"] == expected.tolerance_scale
    assert d["n_negative"] == int((expected["cv-residual"] < 0).sum())


def gain_of(t: float, n: int = 100) -> np.ndarray:
    """Per-row gains over removing nothing whose mean is ``t`` row-level standard errors."""
    noise = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    return noise + t * noise.std(ddof=1) / np.sqrt(n)


def test_the_gate_keeps_everything_unless_a_removal_beats_nothing_by_the_bound():
    none = np.full(100, 5.0)
    bound = significance_bound(1)  # one removal proposed: the one-sided 5 % bound
    assert np.isclose(bound, 1.6448536, atol=1e-6)
    for t, earned in ((0.5 * bound, False), (1.01 * bound, True), (3 * bound, True)):
        losses = {(): none, (7,): none - gain_of(t)}
        assert np.isclose(standard_error(gain_of(t), None) * t, gain_of(t).mean())
        # The one-standard-error rule alone removes as soon as the gain passes one error.
        assert choose(losses, {(): 0, (7,): 1}) == ((7,) if t > 1 else ())
        assert choose_gated(losses, {(): 0, (7,): 1}) == ((7,) if earned else ())


def test_the_gate_measures_against_the_baseline_it_is_given():
    """With rows every proposal removes (the views' contradictions) the baseline is their key,
    not (); a baseline whose re-fit stopped early is measured by the losses passed for it."""
    none = np.full(100, 5.0)
    losses = {(3,): none, (3, 7): none - gain_of(2.5), (3, 8, 9): none - gain_of(1.5)}
    removed = {(3,): 1, (3, 7): 2, (3, 8, 9): 3}
    assert choose_gated(losses, removed, bound=2.0, baseline=(3,)) == (3, 7)
    assert choose_gated(losses, removed, bound=3.0, baseline=(3,)) == (3,)
    later = {k: v for k, v in losses.items() if k != (3,)}
    assert choose_gated(later, removed, bound=2.0, baseline=(3,), baseline_losses=none) == (3, 7)
    assert choose_gated(later, removed, bound=3.0, baseline=(3,), baseline_losses=none) == (3,)


def test_the_re_fits_lottery_counts_in_the_gate_and_the_one_standard_error_rule():
    none = np.full(100, 5.0)
    gain = gain_of(2.5)
    error = standard_error(gain, None)
    assert np.isclose(comparison_error(gain, None, 0.3 * error**2), np.sqrt(1.6) * error)
    losses = {(): none, (7,): none - gain}
    removed = {(): 0, (7,): 1}
    # 2.5 errors beat 2 x sqrt(1 + 2 x lottery / error^2) errors while the lottery < 0.28 error^2.
    assert choose_gated(losses, removed, bound=2.0) == (7,)
    assert choose_gated(losses, removed, bound=2.0, lottery=0.25 * error**2) == (7,)
    assert choose_gated(losses, removed, bound=2.0, lottery=0.3 * error**2) == ()
    # A removal 1.5 errors behind the best is within one error once the lottery adds 1.25 of them
    # squared (twice): the fewer rows are taken.
    behind = {(): none, (1,): none - gain_of(4.0) + gain_of(1.5), (1, 2): none - gain_of(4.0)}
    rows = {(): 0, (1,): 1, (1, 2): 2}
    assert choose(behind, rows) == (1, 2)
    error = standard_error(gain_of(1.5), None)
    assert choose(behind, rows, lottery=0.5 * error**2) == (1, 2)  # sqrt(2) < 1.5
    assert choose(behind, rows, lottery=0.7 * error**2) == (1,)  # sqrt(2.4) > 1.5


def test_a_later_round_needs_the_stricter_of_its_bound_and_the_lottery_bound():
    none = np.full(100, 5.0)
    gain = gain_of(3.5)
    error = standard_error(gain, None)
    losses = {(): none, (7,): none - gain}
    removed = {(): 0, (7,): 1}
    lottery = 0.5 * error**2  # the lottery widens the error sqrt(2) times: 2 x 1.41 = 2.83 < 3.5
    # 3.5 errors fail 3 x 1.41 = 4.24 with the lottery in the later round's bound ...
    assert choose_gated(losses, removed, bound=3.0, lottery=lottery) == ()
    # ... and pass the stricter of 3 errors and 2 x 1.41: 3 alone, 2.83 with the lottery.
    assert choose_gated(losses, removed, bound=3.0, lottery=lottery, lottery_bound=2.0) == (7,)
    # Where the lottery bound is the stricter it decides: 2 x sqrt(1 + 2 x 2) = 4.47 > 3.5.
    assert choose_gated(losses, removed, bound=3.0, lottery=2.0 * error**2,
                        lottery_bound=2.0) == ()
    assert choose_gated(losses, removed, bound=4.0, lottery=0.0, lottery_bound=2.0) == ()


def test_the_lottery_is_the_placebos_spread_of_gains_beyond_their_sampling_error():
    none = np.full(100, 5.0)
    # Gains without spread over the rows: no sampling error, the lottery is their variance.
    exact = [none - 0.1, none - 0.3, none - 0.2]
    assert np.isclose(lottery_variance(none, exact, None), np.var([0.1, 0.3, 0.2], ddof=1))
    # The same mean gain with spread: what the gains' spread shows is all sampling error.
    noisy = [none - gain_of(1.0), none - gain_of(1.0)[::-1]]
    assert lottery_variance(none, noisy, None) == 0.0
    assert lottery_variance(none, exact[:1], None) == 0.0  # one placebo says nothing


def test_placebos_remove_random_whole_units_of_the_proposals_sizes_beyond_the_settled():
    n = 200
    settled = np.zeros(n, dtype=bool)
    settled[[0, 1, 2]] = True
    units = np.arange(n) // 4  # moments of 4 views
    sizes = [5, 9, 40, 41, 120]
    masks = placebo_masks(sizes, settled, units, 5, seed=3)
    assert len(masks) == 5
    for mask, size in zip(masks, sorted(sizes), strict=True):
        assert mask[settled].all()
        beyond = mask & ~settled
        assert size <= beyond.sum() < size + 4  # whole units, the first reaching the size
        for unit in np.unique(units[beyond]):  # every free row of a touched unit goes
            assert beyond[(units == unit) & ~settled].all()
    again = placebo_masks(sizes, settled, units, 5, seed=3)
    assert all(np.array_equal(a, b) for a, b in zip(masks, again, strict=True))
    other = placebo_masks(sizes, settled, units, 5, seed=4)
    assert not all(np.array_equal(a, b) for a, b in zip(masks, other, strict=True))
    # Two placebos spread over the sizes take the smallest and the largest; rows without units.
    two = placebo_masks(sizes, settled, None, 2, seed=0)
    assert [int((m & ~settled).sum()) for m in two] == [5, 120]
    assert placebo_masks([], settled, None, 4, seed=0) == []
    # From a pool (the rows no proposal removes) only; at least one of its units stays.
    pool = units >= 20
    pooled = placebo_masks([10, 300], settled, units, 2, seed=1, pool=pool)
    assert all(not (m & ~settled & ~pool).any() for m in pooled)
    assert int((pooled[1] & ~settled).sum()) == pool.sum() - 4


def test_auto_counts_the_placebos_lottery_and_without_placebos_none():
    train, ref, _ = make_sets(n_train=200, n_ref=80, bad_frac=0.1, seed=7)
    policy, _ = fit_policy(train, "linear")
    d = auto(policy, train, ref, AutoOptions(placebos=4, rounds=1), seed=3).diagnostics
    assert d["placebo_refits"] == len(d["placebo_sizes"]) == len(d["placebo_gains"]) == 4
    assert d["lottery_sd"] >= 0.0
    sizes = [c["n_removed"] for c in d["candidates"] if c["detector"] != "none"]
    assert min(sizes) <= min(d["placebo_sizes"]) and max(d["placebo_sizes"]) <= max(sizes)
    off = auto(policy, train, ref, AutoOptions(placebos=0, rounds=1), seed=3).diagnostics
    assert off["lottery_sd"] == 0.0 and off["placebo_refits"] == 0 and not off["placebo_gains"]
    with pytest.raises(DemoscrubError, match="placebos"):
        AutoOptions(placebos=-1)


def test_the_bound_grows_with_the_number_of_removals_proposed():
    bounds = [significance_bound(k) for k in (1, 5, 20)]
    assert bounds == sorted(bounds) and np.isclose(bounds[2], 2.8070338, atol=1e-6)



def null_and_true_gains(rng, gain: float, episodes: int = 40, rows: int = 5):
    """Validation losses of 15 proposals whose effect is episode-level noise; the fourth also
    lowers every loss by ``gain``."""
    clusters = np.repeat(np.arange(episodes), rows)
    none = rng.gamma(2.0, 1.0, size=episodes * rows)
    losses, removed = {(): none}, {(): 0}
    for p in range(15):
        noise = rng.normal(0, 0.15, episodes)[clusters] + rng.normal(0, 0.05, len(none))
        losses[(p,)] = none + noise - (gain if p == 3 else 0.0)
        removed[(p,)] = 10 * (p + 1)
    return losses, removed, clusters


def test_a_confirmed_choice_resists_the_luck_of_the_best_of_many_and_keeps_a_real_gain():
    rng = np.random.default_rng(0)
    chance = {"one-se": 0, "confirmed": 0}
    for draw in range(100):
        losses, removed, clusters = null_and_true_gains(rng, 0.0)
        chance["one-se"] += choose(losses, removed, clusters) != ()
        chance["confirmed"] += choose_confirmed(losses, removed, clusters, seed=draw) != ()
    # With nothing to gain, the best of 15 noisy removals beats removing nothing by more than
    # one error in most draws; confirmed on the other half, at most half as often.
    assert chance["one-se"] >= 80 and chance["confirmed"] <= chance["one-se"] / 2
    found = sum(
        choose_confirmed(*null_and_true_gains(rng, 0.2), seed=draw) == (3,) for draw in range(50)
    )
    assert found == 50


def test_a_confirmed_choice_is_one_of_the_proposals_and_takes_the_seed():
    losses, removed, clusters = null_and_true_gains(np.random.default_rng(1), 0.0)
    picks = {choose_confirmed(losses, removed, clusters, seed=s) for s in range(20)}
    assert picks <= set(losses) and len(picks) > 1
    again = choose_confirmed(losses, removed, clusters, seed=3)
    assert again == choose_confirmed(losses, removed, clusters, seed=3)
    # A gain that no other half can see (one episode's rows only) never stands.
    one = {(): losses[()], (0,): losses[()] - 5.0 * (clusters == 0)}
    assert choose_confirmed(one, {(): 0, (0,): 1}, clusters) == ()
    # Without clusters the halves are of rows, and a uniform gain stands.
    uniform = {(): losses[()], (0,): losses[()] - 0.5}
    assert choose_confirmed(uniform, {(): 0, (0,): 1}) == (0,)


def test_the_forest_candidates_are_the_forest_cross_validation_against_the_anchor_part():
    from demoscrub.detectors.crossval import cv_residual
    from demoscrub.detectors.forest import cv_forest

    train, ref, _ = make_sets(n_train=200, n_ref=80, bad_frac=0.1, seed=10)
    policy, _ = fit_policy(train, "linear")
    options = AutoOptions(candidates=("cv-residual", "cv-forest", "cv-forest+cv"))
    anchor, _ = split_reference(ref, options.validation_share, seed=2)
    scores = candidate_scores(policy, train, anchor, options, seed=2, quiet=True)
    assert list(scores) == ["cv-residual", "cv-forest", "cv-forest+cv"]
    forest = cv_forest(policy, train, anchor, options.crossval(), seed=2)
    row = cv_residual(policy, train, anchor, options.crossval(), seed=2)
    np.testing.assert_array_equal(scores["cv-forest"], forest.score)
    np.testing.assert_array_equal(scores["cv-residual"], row.score)
    # Each as the share of its own tolerance, the smaller of the two.
    shares = np.minimum(forest.score / forest.diagnostics["tolerance"],
                        row.score / row.diagnostics["tolerance"])
    np.testing.assert_allclose(scores["cv-forest+cv"], shares, rtol=1e-12)
    assert not {"cv-forest", "cv-forest+cv"} & set(AutoOptions().candidates)  # asked for


def heavy_tailed_sets(df: float | None, seed: int):
    """A clean training and reference set of a = W s + noise, the noise Student-t with
    ``df`` degrees of freedom (Gaussian when None): correct demonstrations, some of them far."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(4, 3)) / 2

    def demos(n: int, prefix: str) -> DemoSet:
        states = rng.normal(size=(n, 4))
        noise = rng.standard_t(df, size=(n, 3)) if df else rng.normal(size=(n, 3))
        episodes = np.repeat(np.arange(n // 5), 5).astype(str)
        return DemoSet(states, states @ w + 0.05 * noise, [f"state.{i}" for i in range(4)],
                       [f"action.{i}" for i in range(3)], None, np.char.add(prefix, episodes))

    return demos(400, "t"), demos(200, "r")


def test_the_teachers_heavy_tail_widens_the_residual_tolerances_and_a_gaussian_one_does_not():
    for df, widened in ((2.0, True), (None, False)):
        train, ref = heavy_tailed_sets(df, seed=3)
        policy, _ = fit_policy(train, "linear")
        anchor, validation = split_reference(ref, AutoOptions().validation_share, seed=0)
        plain = candidate_scores(policy, train, anchor, AutoOptions(), seed=0, quiet=True)
        taught = candidate_scores(policy, train, anchor, AutoOptions(), seed=0, quiet=True,
                                  validation=validation)
        assert plain.tolerance_scale == 1.0
        if widened:  # Student-t noise: the Gaussian rule takes the far correct rows for errors
            assert taught.tolerance_scale > 1.5
            for name in ("residual", "refit-residual", "cv-residual"):
                assert (taught[name] < 0).sum() < 0.5 * (plain[name] < 0).sum(), name
        else:
            assert taught.tolerance_scale < 1.3
        # The same rows, the same order: only the zero point moves, by the same amount for all.
        for name in ("residual", "refit-residual", "cv-residual"):
            shift = taught[name] - plain[name]
            np.testing.assert_allclose(shift, shift[0], rtol=1e-9, atol=1e-12)


def test_the_tail_scale_is_the_teachers_quantile_ratio_over_the_chi2_ones_and_never_below_1():
    from demoscrub.detectors.residual import chi2_quantile, outlier_tolerance, tail_scale

    rng = np.random.default_rng(0)
    k = 8
    gaussian = (rng.normal(size=(20000, k)) ** 2).mean(1)
    assert tail_scale(gaussian, k) < 1.05  # the chi-square rule's own tail: next to no change
    heavy = gaussian * np.exp(rng.normal(size=len(gaussian)))
    train = gaussian * 3.0
    widened = outlier_tolerance(train, k) * tail_scale(heavy, k)
    # = the training set's median times the teacher's own 97.5 % / 50 % ratio
    want = np.median(train) * np.quantile(heavy, 0.975) / np.median(heavy)
    assert widened == pytest.approx(want, rel=1e-12)
    assert tail_scale(0.5 * np.ones(50), k) == 1.0  # lighter than chi2: the Gaussian rule stays
    assert tail_scale(np.zeros(5), k) == 1.0
    assert chi2_quantile(0.975, k) > chi2_quantile(0.5, k)


def test_the_teachers_policy_is_derived_only_for_candidates_whose_tolerance_it_widens():
    train, ref = heavy_tailed_sets(2.0, seed=3)
    policy, _ = fit_policy(train, "linear")
    anchor, validation = split_reference(ref, AutoOptions().validation_share, seed=0)
    for candidates, widened in ((("cv-episode",), False), (("cv-episode", "cv-residual"), True)):
        scores = candidate_scores(policy, train, anchor, AutoOptions(candidates=candidates),
                                  seed=0, quiet=True, validation=validation)
        assert (scores.tolerance_scale > 1.5) == widened, candidates


def test_the_log_criterion_is_log1p_of_the_loss_over_the_knee_and_scale_free():
    rng = np.random.default_rng(0)
    losses = rng.gamma(0.5, 2.0, size=50)
    np.testing.assert_array_equal(criterion_losses(losses, None), losses)
    np.testing.assert_allclose(criterion_losses(losses, 0.3), np.log(0.3 + losses) - np.log(0.3))
    np.testing.assert_allclose(criterion_losses(7.0 * losses, 7.0 * 0.3),
                               criterion_losses(losses, 0.3))


def test_under_the_log_criterion_one_far_row_cannot_outweigh_many_nearer_ones():
    """Removal A halves 39 of 40 validation losses and leaves one 60x the teacher's typical one:
    its mean squared loss is twice removing nothing's, its mean log loss well below it."""
    none = np.ones(40)
    a = np.full(40, 0.5)
    a[7] = 60.0
    removed = {(): 0, (1, 2): 2}
    squared = {(): none, (1, 2): a}
    assert choose(squared, removed) == ()
    logged = {key: criterion_losses(values, 1.0) for key, values in squared.items()}
    assert choose(logged, removed) == (1, 2)


def test_the_knee_is_the_median_validation_loss_of_theta_hat_and_auto_reports_it():
    train, ref, _ = make_sets(n_train=200, n_ref=80, seed=7)
    policy, _ = fit_policy(train, "linear")
    options = AutoOptions(criterion="log", rounds=1)
    anchor, validation = split_reference(ref, options.validation_share, 3)
    knee = criterion_knee(policy, validation, options)
    expected = np.median(demonstration_losses(policy.module, validation.states,
                                              validation.actions))
    assert knee == pytest.approx(expected, rel=1e-12) and knee > 0
    assert criterion_knee(policy, validation, AutoOptions(criterion="squared")) is None
    d = auto(policy, train, ref, options, seed=3).diagnostics
    assert d["criterion"] == "log" and d["criterion_knee"] == pytest.approx(knee, rel=1e-12)
    # The linear policy's re-fit removing nothing is theta_hat itself: its criterion is exact.
    none = next(c for c in d["candidates"] if c["detector"] == "none")
    held = demonstration_losses(policy.module, validation.states, validation.actions)
    assert none["validation_loss"] == pytest.approx(np.log1p(held / knee).mean(), rel=1e-6)


def test_an_unknown_criterion_is_refused_naming_the_known_ones():
    with pytest.raises(DemoscrubError, match="unknown criterion 'mae'.*log, squared"):
        AutoOptions(criterion="mae")


def test_put_back_returns_the_rows_the_model_gets_right_and_never_the_misleading_ones():
    train, ref, _ = make_sets(n_train=300, n_ref=120, bad_frac=0.0, seed=11)
    policy, _ = fit_policy(train, "linear")
    mask = np.zeros(len(train), dtype=bool)
    mask[::3] = True  # 100 clean rows proposed for removal, and 50 more made misleading
    demos = train.subset(np.arange(len(train)))
    wrong = np.flatnonzero(mask)[::2]
    demos.actions[wrong] += 3.0
    held = demonstration_losses(policy.module, ref.states, ref.actions)
    back = put_back_rows(policy.module, demos, mask, held, 0.5, None)
    assert back.shape == (mask.sum(),)
    assert not back[::2].any()  # every misleading row stays out
    assert 0.3 <= back[1::2].mean() <= 0.7  # clean rows beat the median about half the time
    # The quantile is the criterion's: under log(1 + L / c) the same rows go back.
    knee = float(np.median(held))
    np.testing.assert_array_equal(
        put_back_rows(policy.module, demos, mask, criterion_losses(held, knee), 0.5, knee), back)
    wider = put_back_rows(policy.module, demos, mask, held, 0.9, None)
    assert (wider >= back).all() and wider.sum() > back.sum() and not wider[::2].any()


def test_auto_puts_back_what_its_re_fit_gets_right_and_algorithm1_removes_the_rest():
    train, ref, bad = make_sets(n_train=300, n_ref=120, bad_frac=0.1, seed=6)
    policy, _ = fit_policy(train, "mlp", seed=2)
    options = AutoOptions(rounds=1, criterion="squared")
    once = auto(policy, train, ref, options, seed=2)
    back = auto(policy, train, ref, replace(options, put_back=0.9), seed=2)
    d = back.diagnostics
    without = set(algorithm1(once.score, once.diagnostics["alpha"]).removed.tolist())
    removed = algorithm1(back.score, d["alpha"]).removed
    assert d["n_put_back"] > 0 and d["choice_rounds"][0]["n_put_back"] == d["n_put_back"]
    assert len(removed) == d["n_removed_chosen"] == len(without) - d["n_put_back"]
    assert set(removed.tolist()) < without
    assert np.isin(removed, bad).mean() >= np.isin(sorted(without), bad).mean()
    assert sum(c["put_back"] for c in d["candidates"]) == 1


def test_put_back_outside_zero_to_one_is_refused():
    for value in (-0.1, 1.0, 1.5):
        with pytest.raises(DemoscrubError, match="put_back must lie in"):
            AutoOptions(put_back=value)
