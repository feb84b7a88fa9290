"""`auto` chooses again on what a choice keeps, with the policy re-fitted without the removed
rows, while a later round beats removing nothing more beyond chance."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from conftest import make_sets

from demoscrub.cli.main import cli
from demoscrub.data.io import write_demoset
from demoscrub.detectors.select import AutoOptions, auto, removal, removed_first
from demoscrub.errors import DemoscrubError
from demoscrub.handling import algorithm1
from demoscrub.pipeline import fit_policy
from demoscrub.policies.fit import policy_l2, refit_model


@pytest.fixture(scope="module")
def memorised():
    """A third of the demonstrations misleading, and an MLP that memorises many of them: one
    choice finds 0.3 of them (set seed 1)."""
    train, ref, bad = make_sets(n_train=300, n_ref=120, bad_frac=0.35, seed=1)
    policy, _ = fit_policy(train, "mlp", seed=0)
    once = auto(policy, train, ref, AutoOptions(rounds=1), seed=0)
    again = auto(policy, train, ref, AutoOptions(rounds=3), seed=0)
    return train, ref, np.isin(np.arange(len(train)), bad), policy, once, again


def removed_by(scores) -> np.ndarray:
    return removal(scores.score, scores.diagnostics["alpha"], None)


def test_choosing_again_finds_what_the_memorising_policy_hid(memorised):
    train, _, bad, _, once, again = memorised
    first, rounds = removed_by(once), removed_by(again)
    assert len(again.diagnostics["choice_rounds"]) >= 2
    assert len(once.diagnostics["choice_rounds"]) == 1
    recall_once, recall = bad[first].sum() / bad.sum(), bad[rounds].sum() / bad.sum()
    assert recall >= 2 * recall_once and bad[rounds].mean() >= 0.8


def test_each_round_removes_before_the_next_and_the_rounds_add_up(memorised):
    train, _, _, _, once, again = memorised
    d = again.diagnostics
    order = algorithm1(again.score, d["alpha"]).removed
    first = np.flatnonzero(removed_by(once))
    assert d["choice_rounds"][0] == once.diagnostics["choice_rounds"][0]
    assert len(order) == d["n_removed_chosen"] == sum(r["n_removed"] for r in d["choice_rounds"])
    # The first round's rows come first, in the order the first round removed them.
    np.testing.assert_array_equal(order[: len(first)],
                                  algorithm1(once.score, once.diagnostics["alpha"]).removed)
    assert d["refits"] == sum(r["refits"] for r in d["choice_rounds"])


def test_a_later_round_weighs_the_proposals_auto_makes_on_the_kept_rows(memorised):
    """Round 2 is `auto` on what round 1 keeps, the policy re-fitted without the removed rows
    (as each proposal's re-fit is made): the same proposals, the same validation losses (by the
    squared criterion: the log one keeps the first round's knee for every round)."""
    train, ref, _, policy, _, _ = memorised
    options = AutoOptions(criterion="squared")
    once = auto(policy, train, ref, replace(options, rounds=1), seed=0)
    again = auto(policy, train, ref, replace(options, rounds=3), seed=0)
    kept = ~removed_by(once)
    model, _ = refit_model(policy.module, train.states[kept], train.actions[kept],
                           l2=policy_l2(policy), max_iter=AutoOptions().refit_max_iter)
    alone = auto(replace(policy, module=model), train.subset(kept), ref,
                 replace(options, rounds=1), seed=0)
    second = again.diagnostics["choice_rounds"][1]
    assert second["candidates"] == alone.diagnostics["candidates"]
    # Chosen beyond chance: a removal whose gain over removing nothing more is significant.
    assert second["chosen"] == "none" or second["validation_loss_chosen"] < second[
        "validation_loss_none"]


@pytest.mark.parametrize("seed", range(3))
def test_rows_removed_earlier_go_first_and_the_rest_as_the_last_round_alone(seed):
    rng = np.random.default_rng(seed)
    n = 200
    earlier = [rng.choice(n, 15, replace=False)]
    rest = np.setdiff1d(np.arange(n), earlier[0])
    later = [rng.choice(rest, 10, replace=False)]
    rows = np.setdiff1d(rest, later[0])
    values = rng.normal(0.5, 1.0, len(rows)) * rng.choice([1e-3, 1.0, 50.0])
    score = removed_first(values, [earlier[0], later[0]], n, rows)
    for alpha in (0.0, 0.05, 0.2, 0.9):
        order = algorithm1(score, alpha).removed
        np.testing.assert_array_equal(order[:25], np.concatenate([earlier[0], later[0]]))
        np.testing.assert_array_equal(order[25:], rows[algorithm1(values, alpha).removed])


def test_a_first_round_that_removes_nothing_costs_no_second():
    train, ref, _ = make_sets(n_train=300, n_ref=120, bad_frac=0.0, seed=5)
    policy, _ = fit_policy(train, "linear")
    # By the squared criterion nothing earns removal on this clean set.
    d = auto(policy, train, ref, AutoOptions(criterion="squared"), seed=1).diagnostics
    rounds = d["choice_rounds"]
    assert [r["chosen"] for r in rounds] == ["none"] and d["refits"] == rounds[0]["refits"]


def test_a_first_round_removal_must_beat_removing_nothing_by_the_gain_bound(memorised):
    """The same proposals and re-fits under every bound: one beyond every gain removes nothing,
    one of 0 takes a removal only if it lowers the validation loss."""
    train, ref, _, policy, _, _ = memorised
    runs = {bound: auto(policy, train, ref, AutoOptions(rounds=1, gain_bound=bound), seed=0)
            for bound in (None, 0.0, 1e6)}
    tables = {b: r.diagnostics["choice_rounds"][0] for b, r in runs.items()}
    assert len({t["refits"] for t in tables.values()}) == 1
    assert tables[1e6]["chosen"] == "none" and tables[1e6]["n_removed"] == 0
    assert not removed_by(runs[1e6]).any()
    zero = tables[0.0]
    assert zero["chosen"] != "none"
    assert zero["validation_loss_chosen"] < zero["validation_loss_none"]
    with pytest.raises(DemoscrubError, match="gain_bound"):
        AutoOptions(gain_bound=-1.0)


def test_rounds_must_be_positive_and_name_a_detectors_rounds(tmp_path):
    with pytest.raises(Exception, match="rounds must be"):
        AutoOptions(rounds=0)
    train, ref, _ = make_sets(n_train=60, n_ref=30, seed=2)
    write_demoset(train, tmp_path / "t.csv")
    write_demoset(ref, tmp_path / "r.csv")
    base = ["clean", str(tmp_path / "t.csv"), str(tmp_path / "r.csv"), "--policy", "linear",
            "--out", str(tmp_path / "o.csv")]
    done = CliRunner().invoke(cli, [*base, "--rounds", "0"])
    assert done.exit_code == 2 and "--rounds" in done.output
    done = CliRunner().invoke(cli, [*base, "--detector", "cv-residual", "--rounds", "2"])
    assert done.exit_code != 0 and "has no option 'rounds'" in done.output
    assert not (tmp_path / "o.csv").exists()
    # refit-residual's rounds are its rounds of trimming and re-fitting.
    done = CliRunner().invoke(cli, [*base, "--detector", "refit-residual", "--rounds", "2",
                                    "--json", "-q"])
    assert done.exit_code == 0, done.output
    assert len(json.loads(done.stdout)["diagnostics"]["rounds"]) == 2


def test_clean_says_what_each_round_chose(tmp_path, memorised):
    train, ref, *_ = memorised
    write_demoset(train, tmp_path / "t.csv")
    write_demoset(ref, tmp_path / "r.csv")
    done = CliRunner().invoke(cli, ["clean", str(tmp_path / "t.csv"), str(tmp_path / "r.csv"),
                                    "--out", str(tmp_path / "o.csv"), "-q"])
    assert done.exit_code == 0, done.output
    assert "round 2, the policy re-fitted without them:" in done.output
    assert "rows removed in all" in done.output
    once = CliRunner().invoke(cli, ["clean", str(tmp_path / "t.csv"), str(tmp_path / "r.csv"),
                                    "--out", str(tmp_path / "p.csv"), "-q", "--rounds", "1"])
    assert once.exit_code == 0 and "round 2" not in once.output


def test_clean_takes_the_gain_bound_and_says_it(tmp_path, memorised):
    """--gain-bound reaches auto's choice: beyond every gain nothing is removed and the set is
    written whole; the rule it chose by is printed; other detectors and negative bounds are
    refused in one line, writing nothing."""
    train, ref, *_ = memorised
    write_demoset(train, tmp_path / "t.csv")
    write_demoset(ref, tmp_path / "r.csv")
    base = ["clean", str(tmp_path / "t.csv"), str(tmp_path / "r.csv"), "-q", "--rounds", "1"]
    done = CliRunner().invoke(cli, [*base, "--out", str(tmp_path / "o.csv"),
                                    "--gain-bound", "1e6"])
    assert done.exit_code == 0, done.output
    assert "auto: chose to remove nothing" in done.output
    assert "beating removing nothing by 1e+06 standard errors" in done.output
    assert len(pd.read_csv(tmp_path / "o.csv")) == len(train)
    for extra in (["--gain-bound", "-1"], ["--detector", "cv-residual", "--gain-bound", "2"]):
        refused = CliRunner().invoke(cli, [*base, "--out", str(tmp_path / "p.csv"), *extra])
        assert refused.exit_code == 2 and "gain" in refused.output.replace("_", "-")
        assert not (tmp_path / "p.csv").exists()
