"""Several camera views of a moment: the benchmark films them, and the detectors use them."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from conftest import make_sets

from demoscrub.cli.core import VERDICT_REASON
from demoscrub.cli.main import cli
from demoscrub.data.demoset import DemoSet
from demoscrub.data.io import read_demoset, write_demoset
from demoscrub.detectors.crossval import held_out_losses
from demoscrub.detectors.residual import outlier_tolerance
from demoscrub.detectors.select import (
    CONTRADICTED_REASON,
    AutoOptions,
    acquit,
    alpha_removing_only,
    auto,
    candidate_scores,
    contradicted_first,
    kinematic_acquittals,
    removal,
)
from demoscrub.detectors.temporal import frame_lags, lag_scores
from demoscrub.detectors.views import (
    agreement_scores,
    contradictions,
    cv_moment,
    moment_median,
    moments,
    views,
)
from demoscrub.errors import DemoscrubError
from demoscrub.experiments.generator import generate_benchmark
from demoscrub.handling import algorithm1
from demoscrub.pipeline import clean, fit_policy

V = 3


@pytest.fixture(scope="module")
def filmed():
    """The small sessions benchmark with glitches, swaps and mirrors, once with one view and
    once with three."""
    kinds = ("glitch", "mirror", "swap")
    return (generate_benchmark("sessions", small=True, seed=1, errors=kinds),
            generate_benchmark("sessions", small=True, seed=1, errors=kinds, views=V))


def by_moment(demos: DemoSet) -> np.ndarray:
    codes = moments(demos)
    assert codes is not None
    return codes


def test_the_views_of_a_moment_are_consecutive_rows_sharing_its_action(filmed):
    one, three = filmed
    clean = three.clean
    assert len(clean) == V * len(one.clean) and len(three.reference) == V * len(one.reference)
    codes = by_moment(clean)
    np.testing.assert_array_equal(codes, np.repeat(np.arange(len(one.clean)), V))
    np.testing.assert_array_equal(clean.actions, np.repeat(one.clean.actions, V, axis=0))
    # Every view sees the moment from its own camera.
    states = clean.states.reshape(-1, V, clean.states.shape[1])
    assert (np.abs(states[:, 0] - states[:, 1]).max(axis=1) > 1.0).mean() > 0.99


def test_each_moment_keeps_its_single_view_capture_among_its_views(filmed):
    """The one-view benchmark is the same draw: each of its captures is one of the moment's
    views, with the same state (to rounding: the projections of V times the rows may round their
    last bit otherwise, as numpy 1.24's vector loops did in one run) and action, in every set and
    share."""
    one, three = filmed
    for a, b in ((one.clean, three.clean), (one.corrupted[0.32], three.corrupted[0.32]),
                 (one.test, three.test)):
        states = b.states.reshape(len(a), V, -1)
        match = (np.abs(states - a.states[:, None]).max(axis=2) <= 1e-9).sum(axis=1)
        assert (match == 1).all()


def test_an_image_error_is_in_one_view_and_a_moment_error_in_all(filmed):
    one, three = filmed
    share = 0.32
    labels, demos, clean = three.labels[share], three.corrupted[share], three.clean
    kind = labels["kind"].to_numpy().reshape(-1, V)
    bad = labels["misleading"].to_numpy().reshape(-1, V)
    moment_kind = one.labels[share]["kind"].to_numpy()
    actions = demos.actions.reshape(len(kind), V, -1)
    clean_actions = clean.actions.reshape(len(kind), V, -1)
    states_moved = np.abs(demos.states - clean.states).max(axis=1).reshape(-1, V) > 0
    for name in ("glitch", "swap"):
        rows = moment_kind == name
        assert rows.sum() > 20
        assert (bad[rows].sum(axis=1) == 1).all() and (kind[rows] == name).sum() == rows.sum()
    glitch, swap, mirror = (moment_kind == k for k in ("glitch", "swap", "mirror"))
    changed = np.abs(actions - clean_actions).max(axis=2) > 0
    np.testing.assert_array_equal(changed[glitch], bad[glitch] == 1)
    assert not changed[swap].any() and not states_moved[glitch].any()
    np.testing.assert_array_equal(states_moved[swap], bad[swap] == 1)
    assert (bad[mirror] == 1).all() and changed[mirror].all()
    np.testing.assert_array_equal(actions[mirror][:, 0], actions[mirror][:, 2])
    assert labels["misleading"].sum() == 3 * mirror.sum() + glitch.sum() + swap.sum()


def test_errors_on_single_views_count_rows_and_leave_the_other_views_as_recorded():
    """``per_view``: a share of the rows (not of the moments) is wrong, some moments in more than
    one view, each wrong view another pose far from the truth while the moment's other views keep
    the clean action; the shares stay nested."""
    bench = generate_benchmark("sessions", small=True, seed=2, errors=("glitch", "swap"),
                               views=4, per_view=True)
    clean, n = bench.clean, len(bench.clean)
    codes = by_moment(clean)
    for share in (0.08, 0.32):
        labels, demos = bench.labels[share], bench.corrupted[share]
        bad = labels["misleading"].to_numpy() == 1
        assert abs(bad.sum() - share * n) < 1
        assert np.bincount(codes, weights=bad).max() >= 2
        glitch, swap = (labels["kind"].to_numpy() == k for k in ("glitch", "swap"))
        assert glitch.sum() > 0.4 * bad.sum() and swap.sum() > 0.4 * bad.sum()
        changed = np.abs(demos.actions - clean.actions).max(axis=1) > 0
        np.testing.assert_array_equal(changed, glitch)
        assert (labels["angle_error"].to_numpy()[glitch] >= 1.0).all()
        moved = np.abs(demos.states - clean.states).max(axis=1) > 0
        np.testing.assert_array_equal(moved, swap)
    small, large = (bench.labels[s]["misleading"].to_numpy() == 1 for s in (0.08, 0.32))
    assert (large[small]).all()
    np.testing.assert_array_equal(bench.corrupted[0.08].actions[small],
                                  bench.corrupted[0.32].actions[small])


def test_errors_on_single_views_need_views_and_one_image_kinds(tmp_path):
    with pytest.raises(DemoscrubError, match="need several views"):
        generate_benchmark("sessions", small=True, errors=("glitch",), per_view=True)
    with pytest.raises(DemoscrubError, match="'mirror' is shared by every view"):
        generate_benchmark("sessions", small=True, errors=("glitch", "mirror"), views=3,
                           per_view=True)
    out = tmp_path / "bench"
    result = CliRunner().invoke(cli, ["benchmark", "nao-imitation", "--out", str(out),
                                      "--regime", "sessions", "--small", "--errors", "lag",
                                      "--views", "3", "--per-view", "-q"])
    assert result.exit_code == 2 and "--per-view: error kind 'lag'" in result.output
    assert len(result.output.strip().splitlines()) == 1 and not out.exists()


def test_views_must_be_a_whole_number_in_range():
    for bad in (0, 2.5, 65):
        with pytest.raises(DemoscrubError, match="views must be a whole number"):
            generate_benchmark("iid", small=True, views=bad)
    result = CliRunner().invoke(cli, ["benchmark", "nao-imitation", "--out", "x", "--views",
                                       "0"])
    assert result.exit_code == 2 and "--views" in result.output


def tiny_views(disagree_row: int = 4):
    """Four moments of three views; every view of a moment records one action except one."""
    rng = np.random.default_rng(0)
    actions = np.repeat(rng.normal(size=(4, 2)), V, axis=0)
    actions[disagree_row] += [0.3, -0.4]
    extra = pd.DataFrame({"frame": np.tile(np.repeat([0, 1], V), 2)})
    return DemoSet(rng.normal(size=(12, 3)), actions, episodes=np.repeat([0, 1], 6), extra=extra)


def test_a_view_disagreeing_with_its_moment_is_the_only_negative_by_its_distance():
    demos = tiny_views()
    scores, tolerance = agreement_scores(demos.actions, by_moment(demos))
    assert tolerance == 0.0
    np.testing.assert_allclose(scores[4], -(0.3**2 + 0.4**2) / 2)
    assert (scores[np.arange(12) != 4] == 0).all()
    assert (views(None, demos, demos).score == scores).all()


def test_moments_need_an_episode_and_frame_shared_by_rows():
    demos = tiny_views()
    assert moments(DemoSet(demos.states, demos.actions, episodes=demos.episodes)) is None
    single = DemoSet(demos.states, demos.actions, episodes=np.arange(12),
                     extra=pd.DataFrame({"frame": np.zeros(12)}))
    assert moments(single) is None
    with pytest.raises(DemoscrubError, match="several camera views"):
        views(None, single, single)
    # The same frame in two episodes is two moments.
    assert by_moment(demos).max() == 3
    # Rows without a frame are no views of one moment, whatever their episode.
    gaps = demos.extra.assign(frame=[0, 0, 0, None, None, None, 0, np.nan, 0, 1, 1, 1])
    codes = by_moment(DemoSet(demos.states, demos.actions, episodes=demos.episodes, extra=gaps))
    np.testing.assert_array_equal(codes, [0, 0, 0, 1, 2, 3, 4, 5, 4, 6, 6, 6])


def test_the_moment_median_ignores_one_wrong_view_of_three():
    codes = np.repeat([0, 1], 3)
    np.testing.assert_array_equal(moment_median(np.array([1.0, 1.0, 90.0, 2.0, 5.0, 3.0]), codes),
                                  [1.0, 1.0, 1.0, 3.0, 3.0, 3.0])


def test_cv_moment_is_the_smaller_of_the_row_and_its_moments_median_score():
    train, ref, _ = make_sets(n_train=120, n_ref=60, bad_frac=0.1, seed=3)
    frame = pd.DataFrame({"frame": np.arange(120) // 3 % 4})
    train = DemoSet(train.states, train.actions, episodes=np.arange(120) // 12, extra=frame)
    policy, _ = fit_policy(train, "linear")
    got = cv_moment(policy, train, ref, seed=4)
    held = held_out_losses(policy, train, ref, seed=4)
    row = outlier_tolerance(held.losses[held.kept], train.action_dim) - held.losses
    medians = np.repeat(np.median(held.losses.reshape(-1, 3), axis=1), 3)
    tolerance = got.diagnostics["moment_tolerance"]
    np.testing.assert_allclose(got.score, np.minimum(row, tolerance - medians))


def test_lags_are_found_over_the_moments_as_over_single_views():
    """Identical views of every frame: the lag scores of the moments, given to each view, are the
    single-view scores."""
    rng = np.random.default_rng(2)
    t = np.arange(10)
    predictions = np.sin(rng.uniform(0, 6, (30, 1, 4)) + 0.5 * t[None, :, None]).reshape(-1, 4)
    actions = predictions + rng.normal(0, 0.05, predictions.shape)
    episodes = np.repeat(np.arange(30), 10)
    actions[53:57] = predictions[55:59]
    single, shift = lag_scores(actions, predictions, episodes)
    demos = DemoSet(np.zeros((900, 1)), np.repeat(actions, V, axis=0),
                    episodes=np.repeat(episodes, V),
                    extra=pd.DataFrame({"frame": np.repeat(np.tile(t, 30), V)}))
    scores, shifts = frame_lags(demos, np.repeat(predictions, V, axis=0))
    np.testing.assert_allclose(scores, np.repeat(single, V))
    np.testing.assert_array_equal(shifts, np.repeat(shift, V))
    assert (shifts[53 * V:57 * V] == 2).all()


def test_auto_weighs_the_view_candidates_only_where_moments_have_views():
    plain, ref, _ = make_sets(n_train=120, n_ref=60, seed=5)
    policy, _ = fit_policy(plain, "linear")
    names = set(candidate_scores(policy, plain, ref, AutoOptions(), 0, True))
    assert not {"views", "views+cv", "cv-moment"} & names
    frame = pd.DataFrame({"frame": np.arange(120) // 3 % 4})
    viewed = DemoSet(plain.states, plain.actions, episodes=np.arange(120) // 12, extra=frame)
    scores = candidate_scores(policy, viewed, ref, AutoOptions(), 0, True)
    assert {"views", "views+cv", "cv-moment"} <= set(scores)
    views_flag = scores["views"] < 0
    np.testing.assert_array_equal(scores["views+cv"][views_flag], np.minimum(
        scores["views"], scores["cv-residual"])[views_flag])
    np.testing.assert_array_equal(scores["views+cv"][~views_flag],
                                  scores["cv-residual"][~views_flag])


def test_views_agreeing_exactly_leave_views_cv_the_residuals_slack():
    """Where no view disagrees, views+cv is cv-residual: Algorithm 1 keeps its mild negatives."""
    viewed, ref, _ = multi_view_sets(wrong_views=0)
    policy, _ = fit_policy(viewed, "linear")
    scores = candidate_scores(policy, viewed, ref, AutoOptions(), 0, True)
    assert (scores["views"] == 0).all()
    np.testing.assert_array_equal(scores["views+cv"], scores["cv-residual"])


def test_only_a_view_off_an_exact_majority_of_three_or_more_is_a_contradiction():
    demos = tiny_views()
    codes = by_moment(demos)
    scores, tolerance = agreement_scores(demos.actions, codes)
    np.testing.assert_array_equal(np.flatnonzero(contradictions(scores, tolerance, codes)), [4])
    # Views that never agree exactly (a positive tolerance) contradict nothing.
    assert not contradictions(scores, 1e-3, codes).any()
    # Two views of a moment cannot say which one is wrong.
    pairs = np.repeat(np.arange(6), 2)
    two = agreement_scores(demos.actions, pairs)
    assert (two[0] < 0).sum() == 2 and not contradictions(*two, pairs).any()


@pytest.mark.parametrize("seed", range(4))
def test_contradicted_rows_go_first_and_algorithm1_handles_the_rest_as_alone(seed):
    rng = np.random.default_rng(seed)
    values = rng.normal(0.5, 1.0, 300) * rng.choice([1e-4, 1.0, 30.0])
    contradicted = rng.random(300) < 0.05
    agreement = np.where(contradicted, -rng.uniform(0.1, 2.0, 300), 0.0)
    settled = contradicted_first(values, contradicted, agreement)
    rest = np.flatnonzero(~contradicted)
    for alpha in (0.0, 0.05, 0.1, 0.2, 0.5, 0.99):
        removed = removal(settled, alpha, None)
        assert removed[contradicted].all()
        alone = np.zeros(300, dtype=bool)
        alone[rest[algorithm1(values[rest], alpha).removed]] = True
        np.testing.assert_array_equal(removed & ~contradicted, alone)
    # Among themselves the contradicted go by how far their views disagree.
    order = algorithm1(settled, 0.05).removed[: contradicted.sum()]
    assert (np.diff(agreement[order]) >= 0).all()
    np.testing.assert_array_equal(
        removal(settled, alpha_removing_only(settled, contradicted), None), contradicted)


def multi_view_sets(wrong_views: int, seed: int = 6):
    """A linear task filmed by three views a moment (120 moments, 360 rows), with one view of
    ``wrong_views`` moments recording another moment's action; and its reference set."""
    train, ref, _ = make_sets(n_train=120, n_ref=80, bad_frac=0.0, seed=seed)
    rng = np.random.default_rng(seed)
    states = np.repeat(train.states, V, axis=0) + rng.normal(0, 0.01, (360, train.states.shape[1]))
    actions = np.repeat(train.actions, V, axis=0)
    wrong = V * rng.choice(120, wrong_views, replace=False) + rng.integers(0, V, wrong_views)
    actions[wrong] = actions[(wrong + 7 * V) % 360]
    frame = pd.DataFrame({"frame": np.repeat(np.arange(120) % 10, V)})
    viewed = DemoSet(states, actions, ids=np.array([f"r{i}" for i in range(360)]),
                     episodes=np.repeat(np.arange(120) // 10, V), extra=frame)
    return viewed, ref, np.isin(np.arange(360), wrong)


def test_auto_removes_every_view_the_others_contradict_whatever_it_chooses():
    viewed, ref, wrong = multi_view_sets(wrong_views=9)
    outcome = clean(viewed, ref, "linear", group_by=None)
    d = outcome.scores.diagnostics
    assert d["n_contradicted"] == 9
    assert not outcome.kept_rows[wrong].any()
    assert (outcome.scores.score[wrong] < outcome.scores.score[~wrong].min()).all()
    # Each removed row says why: the views, or the round that chose it; a kept row says nothing.
    reasons = outcome.scores.reasons
    assert (reasons[wrong] == CONTRADICTED_REASON).all()
    assert (reasons[outcome.kept_rows] == "").all()
    removed_by_rounds = (~outcome.kept_rows & ~wrong).sum()
    assert sum(str(r).startswith("round ") for r in reasons) == removed_by_rounds
    # Grouped by episode, one wrong view does not take its episode: nothing is settled.
    policy, _ = fit_policy(viewed, "linear")
    grouped = auto(policy, viewed, ref, AutoOptions(group_by="episode"))
    assert grouped.diagnostics["n_contradicted"] == 0
    # Without views among the candidates the views settle nothing either.
    plain = auto(policy, viewed, ref, AutoOptions(candidates=("cv-residual",)))
    assert plain.diagnostics["n_contradicted"] == 0


def test_clean_says_how_many_rows_the_views_contradict_and_removes_them(tmp_path):
    viewed, ref, wrong = multi_view_sets(wrong_views=5, seed=8)
    write_demoset(viewed, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")
    out = tmp_path / "kept.csv"
    done = CliRunner().invoke(cli, ["clean", str(tmp_path / "train.csv"), str(tmp_path / "ref.csv"),
                                    "--policy", "linear", "--out", str(out)])
    assert done.exit_code == 0, done.output
    assert ("5 rows record an action the other camera views of their moment contradict"
            in done.output)
    kept = read_demoset(out)
    assert len(kept) <= 355 and not set(viewed.ids[wrong]) & set(kept.ids)


def test_the_removal_log_says_why_each_row_goes_and_a_verdict_overrides(tmp_path):
    """`why`: the views for the rows they contradict, the round's choice for the others; a row
    the teacher's verdict removes says so."""
    viewed, ref, wrong = multi_view_sets(wrong_views=5, seed=8)
    write_demoset(viewed, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")
    kept_row = "r1" if not wrong[1] else "r2"
    (tmp_path / "verdicts.json").write_text(json.dumps({
        "format": "demoscrub-review-decisions", "version": 1, "unit": "demonstration",
        "decisions": [{"id": kept_row, "decision": "remove", "time": "2026-12-25T00:00:00Z",
                       "score": 0.0}]}))
    for verdicts in (False, True):
        log = tmp_path / f"removed{int(verdicts)}.csv"
        args = ["clean", str(tmp_path / "train.csv"), str(tmp_path / "ref.csv"), "--policy",
                "linear", "--out", str(tmp_path / f"kept{int(verdicts)}.csv"), "--removed",
                str(log), "-q", "--json"]
        if verdicts:
            args += ["--decisions", str(tmp_path / "verdicts.json")]
        done = CliRunner().invoke(cli, args)
        assert done.exit_code == 0, done.output
        removed = pd.read_csv(log)
        why = dict(zip(removed["id"], removed["why"], strict=True))
        assert all(why[i] == CONTRADICTED_REASON for i in viewed.ids[wrong])
        rounds = json.loads(done.output)["diagnostics"]["choice_rounds"]
        counts = removed["why"].value_counts().to_dict()
        if verdicts:
            assert why[kept_row] == VERDICT_REASON and counts.pop(VERDICT_REASON) == 1
        assert counts.pop(CONTRADICTED_REASON) == 5
        # Round 1's choice counts the contradicted rows it removes first.
        expected = {f"round {k}: {r['chosen']} at alpha {r['alpha']:g}":
                    r["n_removed"] - (5 if k == 1 else 0)
                    for k, r in enumerate(rounds, start=1) if r["chosen"] != "none"}
        assert counts == {k: n for k, n in expected.items() if n}


def hard_and_wrong_views(seed: int = 12):
    """A linear task filmed by three views a moment (120 moments): one view of 10 moments sees
    the state badly (far off, its action right for the true state), and every view of 6 other
    moments records another moment's action; (train, reference, hard rows, wrong rows)."""
    train, ref, _ = make_sets(n_train=120, n_ref=80, bad_frac=0.0, seed=seed)
    rng = np.random.default_rng(seed)
    states = np.repeat(train.states, V, axis=0) + rng.normal(0, 0.01, (360, train.states.shape[1]))
    actions = np.repeat(train.actions, V, axis=0)
    moments_hit = rng.choice(120, 16, replace=False)
    hard = V * moments_hit[:10] + rng.integers(0, V, 10)
    states[hard] += rng.choice([-3.0, 3.0], (10, states.shape[1]))
    wrong = (V * moments_hit[10:, None] + np.arange(V)).ravel()
    actions[wrong] = actions[(wrong + 31 * V) % 360] + 0.8
    frame = pd.DataFrame({"frame": np.repeat(np.arange(120) % 10, V)})
    viewed = DemoSet(states, actions, episodes=np.repeat(np.arange(120) // 10, V), extra=frame)
    return viewed, ref, np.isin(np.arange(360), hard), np.isin(np.arange(360), wrong)


LOSS_CANDIDATES = ("residual", "refit-residual", "cv-residual", "cv-combined", "views+cv",
                   "cv-moment")


def test_the_loss_candidates_judge_a_moments_median_so_a_badly_seen_view_is_kept():
    viewed, ref, hard, wrong = hard_and_wrong_views()
    policy, _ = fit_policy(viewed, "linear")
    by_moment = candidate_scores(policy, viewed, ref, AutoOptions(), 0, True)
    by_view = candidate_scores(policy, viewed, ref, AutoOptions(view_losses="row"), 0, True)
    codes = moments(viewed)
    for name in LOSS_CANDIDATES:
        # One score per moment: the views of a moment share the action judged.
        np.testing.assert_array_equal(by_moment[name], by_moment[name][np.unique(
            codes, return_index=True)[1]][codes], err_msg=name)
        assert not (by_moment[name][hard] < 0).any(), name
        assert (by_moment[name][wrong] < 0).all(), name
    # Judged view by view, the badly seen views are flagged for their own loss.
    for name in LOSS_CANDIDATES:
        assert (by_view[name][hard] < 0).all(), name
        assert (by_view[name][wrong] < 0).all(), name
    for name in ("views", "temporal", "jitter"):  # the policy's losses play no part
        if name in by_moment:
            np.testing.assert_array_equal(by_moment[name], by_view[name])


def test_without_views_the_choice_of_view_losses_changes_nothing():
    train, ref, _ = make_sets(n_train=120, n_ref=60, bad_frac=0.1, seed=5)
    policy, _ = fit_policy(train, "linear")
    by_moment = candidate_scores(policy, train, ref, AutoOptions(), 0, True)
    by_view = candidate_scores(policy, train, ref, AutoOptions(view_losses="row"), 0, True)
    assert list(by_moment) == list(by_view)
    for name in by_moment:
        np.testing.assert_array_equal(by_moment[name], by_view[name], err_msg=name)


def test_an_unknown_view_losses_rule_is_refused_naming_the_known_ones():
    with pytest.raises(DemoscrubError, match="moment, row"):
        AutoOptions(view_losses="camera")


def test_clean_judges_moments_by_default_says_so_and_takes_view_losses_row(tmp_path):
    viewed, ref, hard, wrong = hard_and_wrong_views()
    ids = np.array([f"r{i}" for i in range(len(viewed))])
    viewed = DemoSet(viewed.states, viewed.actions, ids=ids, episodes=viewed.episodes,
                     extra=viewed.extra)
    write_demoset(viewed, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")
    said = "judged each moment's median loss over its camera views"
    outputs = {}
    for rule in (None, "row"):
        out = tmp_path / f"kept-{rule}.csv"
        done = CliRunner().invoke(cli, [
            "clean", str(tmp_path / "train.csv"), str(tmp_path / "ref.csv"), "--policy",
            "linear", "--out", str(out), *(["--view-losses", rule] if rule else [])])
        assert done.exit_code == 0, done.output
        outputs[rule] = set(read_demoset(out).ids)
        assert (said in done.output) == (rule is None), done.output
    assert set(ids[hard]) <= outputs[None]  # every badly seen view kept
    assert not set(ids[wrong]) & outputs[None]
    refused = CliRunner().invoke(cli, ["clean", str(tmp_path / "train.csv"),
                                       str(tmp_path / "ref.csv"), "--view-losses", "camera",
                                       "--out", str(tmp_path / "never.csv")])
    assert refused.exit_code == 2 and not (tmp_path / "never.csv").exists()
    assert "camera" in refused.output


def test_the_view_losses_offered_are_the_ones_auto_knows():
    from demoscrub.detectors.select import VIEW_LOSSES

    for name in ("clean", "influence", "review"):
        for field in ("view_losses", "view_misfits"):
            option = next(p for p in cli.commands[name].params if p.name == field)
            assert tuple(option.type.choices) == VIEW_LOSSES, (name, field)


def test_the_kinematic_candidates_can_judge_a_moments_median_misfit(filmed):
    """``view_misfits="moment"``: every view of a moment gets the tolerance less its views'
    median squared misfit, so a mirrored moment (all views) is flagged and one swapped view is
    not; ``sides`` and the per-view misfits are the same either way."""
    bench = filmed[1]
    demos, kind = bench.corrupted[0.32], bench.labels[0.32]["kind"].to_numpy()
    policy, _ = fit_policy(demos, "linear")
    by_view = candidate_scores(policy, demos, bench.reference, AutoOptions(), 0, True)
    by_moment = candidate_scores(policy, demos, bench.reference,
                                 AutoOptions(view_misfits="moment"), 0, True)
    np.testing.assert_array_equal(by_view.misfit_squared, by_moment.misfit_squared)
    np.testing.assert_array_equal(by_view["sides"], by_moment["sides"])
    codes = moments(demos)
    tolerance = by_moment["kinematic"] + moment_median(by_moment.misfit_squared, codes)
    np.testing.assert_allclose(tolerance, tolerance[0])
    swap, mirror = kind == "swap", kind == "mirror"
    assert (by_view["kinematic"][swap] < 0).mean() > 0.5  # one swapped view of three
    assert (by_moment["kinematic"][swap] < 0).mean() < 0.2
    correct = kind == ""
    # A mirrored moment is as visible in its views' median as in each view ...
    assert (by_moment["kinematic"][mirror] < 0).mean() >= (by_view["kinematic"][mirror] < 0).mean()
    assert (by_moment["kinematic"][mirror] < 0).mean() > 0.7
    # ... and the moment's median flags fewer correct views than each view's own misfit does.
    assert (by_moment["kinematic"][correct] < 0).sum() < (by_view["kinematic"][correct] < 0).sum()
    with pytest.raises(DemoscrubError, match="view misfits 'camera'.*moment, row"):
        AutoOptions(view_misfits="camera")


def test_a_moment_is_acquitted_by_its_views_median_misfit_not_by_one_view():
    codes = np.repeat(np.arange(40), 3)
    rng = np.random.default_rng(3)
    squared = rng.chisquare(12, 120) * 0.01
    squared[3 * 5] = 50.0  # one view of moment 5 the fit cannot read: its median stays small
    squared[3 * 9: 3 * 9 + 3] = 50.0  # every view of moment 9: the angles fit none of them
    acquitted = kinematic_acquittals(squared, codes, 1.0)
    assert acquitted[3 * 5: 3 * 5 + 3].all()
    assert not acquitted[3 * 9: 3 * 9 + 3].any()
    assert acquitted.mean() > 0.9
    # A wider tolerance acquits at least the same rows.
    assert (kinematic_acquittals(squared, codes, 1e4) >= acquitted).all()
    assert kinematic_acquittals(squared, codes, 1e4)[3 * 9]
    values = np.array([-2.0, -1.0, 0.5, 3.0])
    np.testing.assert_array_equal(acquit(values, np.array([True, False, True, False])),
                                  [0.0, -1.0, 0.5, 3.0])
    assert acquit(values, None) is values


def test_the_loss_candidates_flag_no_acquitted_moment_and_the_rest_is_unchanged(filmed):
    bench = filmed[1]
    demos, kind = bench.corrupted[0.32], bench.labels[0.32]["kind"].to_numpy()
    policy, _ = fit_policy(demos, "linear")
    on = candidate_scores(policy, demos, bench.reference, AutoOptions(), 0, True)
    off = candidate_scores(policy, demos, bench.reference, AutoOptions(acquit=False), 0, True)
    assert off.acquitted is None and on.acquitted is not None
    np.testing.assert_array_equal(on.acquitted, kinematic_acquittals(
        on.misfit_squared, moments(demos), on.kinematic_scale))
    assert on.acquitted[kind == ""].mean() > 0.8
    assert on.acquitted[kind == "mirror"].mean() < 0.3  # the angles fit none of the views
    judged = 0
    for name in on:
        if name in ("residual", "refit-residual", "cv-residual", "cv-moment"):  # a loss alone
            assert not (on[name][on.acquitted] < 0).any(), name
            judged += int((off[name][on.acquitted] < 0).sum())
        if "+" in name or name in ("residual", "refit-residual", "cv-residual", "cv-moment",
                                   "cv-combined"):
            # A combination's loss part is acquitted; its other part still judges the row.
            assert (on[name] >= off[name]).all(), name
            np.testing.assert_array_equal(on[name][~on.acquitted], off[name][~on.acquitted],
                                          err_msg=name)
        else:  # the policy-free candidates and cv-episode judge what the loss cannot
            np.testing.assert_array_equal(on[name], off[name], err_msg=name)
    assert judged > 0  # without acquittal some acquitted rows were flagged


def test_acquittal_is_an_option_of_auto_alone(tmp_path):
    train, ref, _ = make_sets(n_train=60, n_ref=30, bad_frac=0.1, seed=2)
    write_demoset(train, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")
    done = CliRunner().invoke(cli, ["clean", str(tmp_path / "train.csv"),
                                    str(tmp_path / "ref.csv"), "--detector", "cv-residual",
                                    "--no-acquit", "--out", str(tmp_path / "never.csv")])
    assert done.exit_code == 2 and not (tmp_path / "never.csv").exists()
    assert "acquit" in done.output and "Traceback" not in done.output
