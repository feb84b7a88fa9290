"""The command line: outputs of each command, and one-line errors (no traceback) for bad input."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from conftest import make_sets

from demoscrub.cli.main import cli
from demoscrub.data.io import read_demoset, write_demoset


@pytest.fixture
def files(tmp_path):
    train, ref, bad = make_sets(n_train=200, n_ref=80, bad_frac=0.1, seed=2)
    write_demoset(train, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")
    write_demoset(ref, tmp_path / "test.csv")
    return tmp_path, bad


def run(*args):
    result = CliRunner().invoke(cli, [str(a) for a in args])
    return result


def digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_influence_writes_one_row_per_demonstration(files):
    d, bad = files
    result = run(
        "influence",
        d / "train.csv",
        d / "ref.csv",
        "--policy",
        "linear",
        "--detector",
        "paper",
        "--out",
        d / "inf.csv",
        "-q",
        "--json",
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    frame = pd.read_csv(d / "inf.csv")
    assert list(frame.columns) == ["row", "id", "episode", "score", "negative"]
    assert len(frame) == 200
    assert summary["n_negative"] == int(frame["negative"].sum())
    assert (frame["negative"] == (frame["score"] < 0)).all()
    assert summary["diagnostics"]["solver"] == "direct"


def test_default_detector_ranks_the_misleading_first(files):
    d, bad = files
    result = run("influence", d / "train.csv", d / "ref.csv", "--policy", "mlp",
                 "--out", d / "scores.csv", "-q", "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["detector"] == "auto"
    # 20 misleading of 200, an MLP that can memorise them: the paper's influence ranks 12 of them
    # among the 20 worst, the in-sample refit-residual 10.
    worst = pd.read_csv(d / "scores.csv").nsmallest(len(bad), "score")["row"]
    assert np.isin(worst, bad).mean() >= 0.85


def test_influence_says_what_auto_chose_as_clean_does(files):
    d, _ = files
    args = (d / "train.csv", d / "ref.csv", "--policy", "linear", "--seed", "1")
    scored = run("influence", *args, "--out", d / "scores.csv")
    cleaned = run("clean", *args, "--out", d / "kept.csv")
    assert scored.exit_code == 0 and cleaned.exit_code == 0, scored.output + cleaned.output

    def choice(output):  # the seconds taken aside
        return [line.split(" re-fits in ")[0] for line in output.splitlines()
                if line.startswith(("auto: chose", "  validation loss"))]

    assert len(choice(scored.output)) == 2 and choice(scored.output) == choice(cleaned.output)
    # The scores say why auto's choice removes a row, and clean removes exactly those rows.
    why = pd.read_csv(d / "scores.csv", keep_default_na=False)["why"]
    kept = read_demoset(d / "kept.csv")
    assert (why != "").sum() == 200 - len(kept) > 0
    assert set(kept.ids) == set(pd.read_csv(d / "train.csv")["id"][why == ""])


def test_influence_options_are_refused_with_a_detector_that_ignores_them(files):
    d, _ = files
    result = run("influence", d / "train.csv", d / "ref.csv", "--policy", "linear",
                 "--detector", "residual", "--solver", "cg", "--damping", "0.1",
                 "--out", d / "o.csv", "-q")
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == [
        "demoscrub: error: detector 'residual' has no option 'solver'; its options are "
        "batch_size"
    ]
    assert not (d / "o.csv").exists()


def test_clean_removes_the_misleading_and_leaves_the_input_alone(files):
    d, bad = files
    before = digest(d / "train.csv")
    result = run(
        "clean",
        d / "train.csv",
        d / "ref.csv",
        "--policy",
        "mlp",
        "--out",
        d / "improved.parquet",
        "--removed",
        d / "removed.csv",
        "-q",
        "--json",
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    assert summary["r_after"] <= summary["alpha"] < summary["r_before"]
    improved = read_demoset(d / "improved.parquet")
    removed = pd.read_csv(d / "removed.csv")
    assert len(improved) + len(removed) == 200
    assert removed["order"].tolist() == list(range(1, len(removed) + 1))
    assert removed["score"].is_monotonic_increasing
    assert np.isin(bad, removed["row"]).mean() > 0.8
    rounds = summary["diagnostics"]["choice_rounds"]
    assert removed["why"].value_counts().to_dict() == {
        f"round {k}: {r['chosen']} at alpha {r['alpha']:g}": r["n_removed"]
        for k, r in enumerate(rounds, start=1) if r["chosen"] != "none"}
    assert digest(d / "train.csv") == before


def test_clean_by_episode_removes_whole_episodes(files):
    d, _ = files
    result = run(
        "clean",
        d / "train.csv",
        d / "ref.csv",
        "--policy",
        "linear",
        "--group-by",
        "episode",
        "--out",
        d / "improved.csv",
        "--removed",
        d / "removed.csv",
        "-q",
    )
    assert result.exit_code == 0, result.output
    improved, removed = read_demoset(d / "improved.csv"), pd.read_csv(d / "removed.csv")
    assert not set(improved.episodes) & set(removed["episode"])
    assert removed.groupby("episode").size().eq(5).all()


def test_train_then_evaluate(files):
    d, _ = files
    assert (
        run("train", d / "train.csv", "--policy", "convnet", "--out", d / "p.pt", "-q").exit_code
        == 0
    )
    result = run("evaluate", d / "p.pt", d / "test.csv", "--json", "--errors", d / "err.csv")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    errors = pd.read_csv(d / "err.csv")["error"]
    assert summary["pcr"] == pytest.approx(100 * (errors <= 0.5).mean())


def test_same_command_same_result(files):
    d, _ = files
    for name in ("a.csv", "b.csv"):
        assert (
            run(
                "influence",
                d / "train.csv",
                d / "ref.csv",
                "--policy",
                "mlp",
                "--seed",
                3,
                "--out",
                d / name,
                "-q",
            ).exit_code
            == 0
        )
    assert digest(d / "a.csv") == digest(d / "b.csv")


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda d: ["influence", d / "absent.csv", d / "ref.csv"], "no such file"),
        (lambda d: ["influence", d / "nostate.csv", d / "ref.csv"], "no state columns"),
        (lambda d: ["influence", d / "noaction.csv", d / "ref.csv"], "no action columns"),
        (lambda d: ["influence", d / "text.csv", d / "ref.csv"], "is not a number"),
        (
            lambda d: ["influence", d / "nan.csv", d / "ref.csv"],
            "line 5, column 'state.0': nan is missing",
        ),
        (lambda d: ["influence", d / "one.csv", d / "ref.csv"], "at least 2"),
        (lambda d: ["influence", d / "train.csv", d / "wide.csv"], "extra 'state.9'"),
        (lambda d: ["influence", d / "dup.csv", d / "ref.csv"], "duplicate id"),
        (
            lambda d: ["clean", d / "train.csv", d / "ref.csv", "--out", d / "train.csv"],
            "never overwrites",
        ),
    ],
)
def test_bad_input_gives_one_line_and_exit_2(files, make, message):
    d, _ = files
    frame = pd.read_csv(d / "train.csv")
    frame.drop(columns=[c for c in frame if c.startswith("state.")]).to_csv(d / "nostate.csv")
    frame.drop(columns=[c for c in frame if c.startswith("action.")]).to_csv(d / "noaction.csv")
    frame.assign(**{"state.1": "x"}).to_csv(d / "text.csv", index=False)
    frame.assign(**{"state.0": frame["state.0"].where(frame.index != 3)}).to_csv(
        d / "nan.csv", index=False
    )
    frame.iloc[:1].to_csv(d / "one.csv", index=False)
    frame.assign(id="same").to_csv(d / "dup.csv", index=False)
    pd.read_csv(d / "ref.csv").assign(**{"state.9": 1.0}).to_csv(d / "wide.csv", index=False)
    args = [*make(d), "--out", d / "o.csv"] if "--out" not in make(d) else make(d)
    result = run(*args, "-q")
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.output
    assert "Traceback" not in result.output


def test_a_real_process_prints_no_traceback(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "demoscrub",
            "influence",
            str(tmp_path / "none.csv"),
            str(tmp_path / "ref.csv"),
            "--out",
            str(tmp_path / "o.csv"),
        ],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2
    assert (
        result.stderr.strip()
        == f"demoscrub: error: {tmp_path / 'none.csv'}: no such file or folder"
    )


def test_auto_chooses_among_the_candidates_given_and_refuses_others_in_one_line(tmp_path):
    train, ref, _ = make_sets(n_train=300, n_ref=120, bad_frac=0.1, seed=5)
    write_demoset(train, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")
    args = ("clean", tmp_path / "train.csv", tmp_path / "ref.csv", "--policy", "linear",
            "--seed", "1", "--json")
    weighed = {}
    for given in ("cv-residual", "refit-residual, residual"):
        done = run(*args, "--candidates", given, "--out", tmp_path / f"{len(weighed)}.csv")
        assert done.exit_code == 0, done.output
        table = json.loads(done.output)["diagnostics"]["candidates"]
        weighed[given] = {row["detector"] for row in table}
    assert weighed == {"cv-residual": {"none", "cv-residual"},
                       "refit-residual, residual": {"none", "refit-residual", "residual"}}
    for bad, message in (
        (("--candidates", "cv-residual,nonsense"), "unknown candidate 'nonsense'; expected"),
        (("--detector", "cv-residual", "--candidates", "cv-residual"),
         "detector 'cv-residual' has no option 'candidates'"),
    ):
        out = tmp_path / "refused.csv"
        done = run(*args, *bad, "--out", out)
        assert done.exit_code == 2 and not out.exists()
        assert message in done.output and len(done.output.strip().splitlines()) == 1


def test_the_outlier_rule_widens_to_the_teachers_tail_unless_gaussian_is_asked_for(tmp_path):
    from test_detectors_select import heavy_tailed_sets

    train, ref = heavy_tailed_sets(2.0, seed=3)  # Student-t noise: correct rows far out
    write_demoset(train, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")
    args = ("clean", tmp_path / "train.csv", tmp_path / "ref.csv", "--policy", "linear",
            "--seed", "0", "--candidates", "cv-residual")
    removed = {}  # here: how many rows each rule puts beyond its tolerance
    for rule in ("teacher", "gaussian"):
        done = run(*args, "--outlier-rule", rule, "--json", "--out", tmp_path / f"{rule}.csv")
        assert done.exit_code == 0, done.output
        summary = json.loads(done.output)
        removed[rule] = summary["diagnostics"]["n_negative"]  # rows beyond the tolerance
        scale = summary["diagnostics"]["tolerance_scale"]
        assert (scale > 1.5) if rule == "teacher" else scale == 1.0
    assert removed["teacher"] < 0.5 * removed["gaussian"]
    said = run(*args, "--out", tmp_path / "said.csv")
    assert "as heavy-tailed as the chi-square rule assumes" in said.output
    out = tmp_path / "refused.csv"
    done = run(*args[:-2], "--detector", "cv-residual", "--outlier-rule", "teacher", "--out", out)
    assert done.exit_code == 2 and not out.exists()
    assert "has no option 'outlier_rule'" in done.output


def test_kinematic_widens_its_tolerance_by_the_teachers_misfits_unless_gaussian(tmp_path):
    from test_detectors_kinematic import heavy_tailed_rows

    from demoscrub.experiments.behaviours import sample_behaviours, sample_poses

    rng = np.random.default_rng(3)
    poses = sample_poses(sample_behaviours(300, rng), rng)
    write_demoset(heavy_tailed_rows(poses[100:], seed=5), tmp_path / "train.csv")
    write_demoset(heavy_tailed_rows(poses[:100], seed=4), tmp_path / "ref.csv")
    args = ("clean", tmp_path / "train.csv", tmp_path / "ref.csv", "--policy", "linear",
            "--detector", "kinematic", "--json")
    negative = {}
    for rule in ("teacher", "gaussian"):
        done = run(*args, "--outlier-rule", rule, "--out", tmp_path / f"{rule}.csv")
        assert done.exit_code == 0, done.output
        diagnostics = json.loads(done.output)["diagnostics"]
        negative[rule] = diagnostics["n_negative"]
        scale = diagnostics["tolerance_scale"]
        assert (scale > 1.0) if rule == "teacher" else scale == 1.0
    assert negative["teacher"] < negative["gaussian"]


def test_sides_removes_the_swapped_rows_and_refuses_another_layout_in_one_line(tmp_path):
    from test_detectors_kinematic import exact_keypoints
    from test_detectors_sides import asymmetric, nao_set

    from demoscrub.experiments.behaviours import sample_behaviours, sample_poses
    from demoscrub.nao.keypoints import swap_sides

    rng = np.random.default_rng(21)
    poses = sample_poses(sample_behaviours(300, rng), rng)
    far = np.flatnonzero(asymmetric(poses[:200]))[:8]
    states = exact_keypoints(poses[:200], seed=1) + rng.normal(0, 1.0, (200, 12))
    states[far] = swap_sides(states[far])
    write_demoset(nao_set(states, poses[:200].copy()), tmp_path / "train.csv")
    write_demoset(nao_set(exact_keypoints(poses[200:], seed=2) + rng.normal(0, 1.0, (100, 12)),
                          poses[200:].copy()), tmp_path / "ref.csv")
    out, log = tmp_path / "kept.csv", tmp_path / "removed.csv"
    done = run("clean", tmp_path / "train.csv", tmp_path / "ref.csv", "--policy", "linear",
               "--detector", "sides", "--alpha", "0.0", "--out", out, "--removed", log)
    assert done.exit_code == 0, done.output
    assert set(far) <= set(pd.read_csv(log)["row"])
    assert (pd.read_csv(log)["why"] == "Algorithm 1 at alpha 0").all()
    train, ref, _ = make_sets(n_train=40, n_ref=20, bad_frac=0.1, seed=0)
    write_demoset(train, tmp_path / "other.csv")
    write_demoset(ref, tmp_path / "other_ref.csv")
    refused = tmp_path / "refused.csv"
    done = run("clean", tmp_path / "other.csv", tmp_path / "other_ref.csv", "--policy", "linear",
               "--detector", "sides", "--out", refused)
    assert done.exit_code != 0 and not refused.exists()
    assert "needs the Nao imitation layout" in done.output
    assert len(done.output.strip().splitlines()) == 1


def test_the_outlier_rules_offered_are_the_ones_auto_knows():
    from demoscrub.detectors.select import OUTLIER_RULES

    for name in ("clean", "influence", "review"):
        option = next(p for p in cli.commands[name].params if p.name == "outlier_rule")
        assert tuple(option.type.choices) == OUTLIER_RULES, name


def test_the_criteria_offered_are_the_ones_auto_knows():
    from demoscrub.detectors.select import CRITERIA

    for name in ("clean", "influence", "review"):
        option = next(p for p in cli.commands[name].params if p.name == "criterion")
        assert tuple(option.type.choices) == CRITERIA, name


def test_clean_puts_back_what_the_re_fit_gets_right_and_says_how_many(tmp_path):
    train, ref, _ = make_sets(n_train=300, n_ref=120, bad_frac=0.1, seed=6)
    write_demoset(train, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")
    args = (tmp_path / "train.csv", tmp_path / "ref.csv", "--policy", "mlp", "--seed", "2",
            "--rounds", "1")
    outputs = {}
    for name, quantile in (("none", "0"), ("back", "0.9")):
        done = run("clean", *args, "--put-back", quantile, "--out", tmp_path / f"{name}.csv")
        assert done.exit_code == 0, done.output
        outputs[name] = done.output
    assert "were put back" not in outputs["none"]
    line = next(x for x in outputs["back"].splitlines() if "were put back" in x)
    n = int(line.split()[0])
    assert n > 0 and "90% quantile" in line
    assert len(pd.read_csv(tmp_path / "back.csv")) == len(pd.read_csv(tmp_path / "none.csv")) + n


def test_clean_judges_by_the_criterion_asked_for_and_says_which(files):
    d, _ = files
    args = (d / "train.csv", d / "ref.csv", "--policy", "linear", "--seed", "1")
    default = run("clean", *args, "--out", d / "kept.csv")
    squared = run("clean", *args, "--criterion", "squared", "--out", d / "squared.csv")
    assert default.exit_code == 0 and squared.exit_code == 0, default.output + squared.output
    assert "  validation loss, mean log(1 + L / " in default.output
    assert "  validation loss: removing nothing" in squared.output
    refused = run("clean", *args, "--detector", "residual", "--criterion", "log",
                  "--out", d / "other.csv")
    assert refused.exit_code != 0 and not (d / "other.csv").exists()
    assert "criterion" in refused.output and len(refused.output.strip().splitlines()) == 1


def test_clean_says_what_auto_chose_and_the_held_out_losses_behind_it(tmp_path):
    for name, bad_frac in (("clean", 0.0), ("bad", 0.1)):
        train, ref, _ = make_sets(n_train=300, n_ref=120, bad_frac=bad_frac, seed=5)
        write_demoset(train, tmp_path / f"{name}.csv")
        write_demoset(ref, tmp_path / f"{name}_ref.csv")
    # By the squared criterion nothing earns removal on this clean set (the log one removes 3).
    nothing = run("clean", tmp_path / "clean.csv", tmp_path / "clean_ref.csv", "--policy",
                  "linear", "--seed", "1", "--criterion", "squared", "--out", tmp_path / "out.csv")
    assert nothing.exit_code == 0, nothing.output
    assert "auto: chose to remove nothing (rows ranked by cv-residual) on 60 held-out" in (
        nothing.output)
    assert "cv-residual scores: negative proportion" in nothing.output
    assert "removed 0 of 300" in nothing.output
    some = run("clean", tmp_path / "bad.csv", tmp_path / "bad_ref.csv", "--policy", "linear",
               "--seed", "1", "--out", tmp_path / "out.csv")
    assert some.exit_code == 0, some.output
    chose = next(line for line in some.output.splitlines() if line.startswith("auto: chose"))
    detector = chose.split()[2]
    # After several rounds the scores are the last removing round's detector's, and it is named.
    ranked = [line.split("ranked by ")[1].split(",")[0] for line in some.output.splitlines()
              if " rows removed in all; the rest are ranked by " in line]
    scoring = ranked[0] if ranked else detector
    assert detector != "to" and f"{scoring} scores: negative proportion" in some.output
    assert "  validation loss, mean log(1 + L / " in some.output
    # Asked for, the placebo re-fits say how far random removals moved the held-out loss; by
    # default there are none, and no line.
    assert "random rows changed" not in some.output and "lottery" not in some.output
    placed = run("clean", tmp_path / "bad.csv", tmp_path / "bad_ref.csv", "--policy", "linear",
                 "--seed", "1", "--placebos", "8", "--out", tmp_path / "out8.csv")
    assert placed.exit_code == 0, placed.output
    assert "  8 re-fits without " in placed.output and " random rows changed the validation" in (
        placed.output)
    refused = run("clean", tmp_path / "bad.csv", tmp_path / "bad_ref.csv", "--policy",
                  "linear", "--placebos", "-1", "--out", tmp_path / "out1.csv")
    assert refused.exit_code == 2 and not (tmp_path / "out1.csv").exists()
