"""The ``reproduce`` command: a --quick run writes the report and prints the headline; --errors
adds the error-kind study."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pandas as pd
import pytest
from click.testing import CliRunner

from demoscrub.cli.experiments import reproduce
from demoscrub.cli.main import cli
from demoscrub.errors import DemoscrubError
from demoscrub.experiments.error_kinds import STUDY_DETECTORS, error_kind_table


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    result = CliRunner().invoke(reproduce, ["--quick", "--regime", "iid", "--quiet", "--json",
                                            "--out", str(out)])
    return out, result


def test_quick_run_writes_the_report(quick_run):
    out, result = quick_run
    assert result.exit_code == 0, result.output
    for name in ("report.md", "report.html", "results.json"):
        assert (out / name).stat().st_size > 0
    assert (out / "figures" / "fig3_influence_iid.png").exists()
    # The error-kind study is asked for, never run by default.
    assert not (out / "error_kinds.csv").exists()
    assert "## Error kinds" not in (out / "report.md").read_text()


def test_report_explains_r_for_the_detector_it_ran(quick_run):
    out, _ = quick_run
    results = json.loads((out / "results.json").read_text())["regimes"]["iid"]
    report = (out / "report.md").read_text()
    assert results["detector"] == "auto"
    assert "r with the auto detector" in report
    assert "Why r is near 0.5" not in report  # the paper detector's explanation
    clean_r = results["sets"]["00"]["r"]
    assert f"Z_tr (clean) {clean_r:.2f}" in report


def test_quick_run_prints_the_headline_as_json(quick_run):
    out, result = quick_run
    headline = json.loads(result.stdout)
    sets = headline["iid"]["sets"]
    assert list(sets) == ["00", "02", "04", "08", "16", "32"]
    assert all(0.0 <= s["pcr_before"] <= 100.0 for s in sets.values())
    assert headline == json.loads((out / "results.json").read_text())["headline"]


def test_headline_table_is_printed_without_json(tmp_path, monkeypatch):
    # The printed table is the headline of the results, whatever produced them.
    from demoscrub import report

    choice = SimpleNamespace(alpha=0.1, best_alphas=[0.05], test_pcr_chosen=80.0,
                             test_pcr_best=81.0, test_pcr_paper_alpha=80.0)
    fake = {"iid": SimpleNamespace(sets={}, alpha_selection=choice, table_iii_set="08")}
    monkeypatch.setattr(report, "reproduce", lambda *args, **kwargs: fake)
    result = CliRunner().invoke(reproduce, ["--out", str(tmp_path), "--quiet"])
    assert result.exit_code == 0
    assert result.stdout == report.headline_text(fake)


def test_an_out_path_that_is_a_file_is_a_user_error(tmp_path):
    target = tmp_path / "file"
    target.write_text("x")
    result = CliRunner().invoke(reproduce, ["--quick", "--out", str(target)])
    assert isinstance(result.exception, DemoscrubError)
    assert "not a folder" in str(result.exception)


@pytest.mark.parametrize("option, value", [("--policy", "nope"), ("--detector", "nope")])
def test_unknown_policy_or_detector_is_a_user_error(tmp_path, option, value):
    result = CliRunner().invoke(reproduce, ["--quick", "--out", str(tmp_path), option, value])
    assert isinstance(result.exception, DemoscrubError)
    assert value in str(result.exception)


#: The columns of demoscrub.experiments.error_kinds.error_kind_table for one kind alone.
ERROR_KIND_COLUMNS = [
    "regime", "errors", "share", "views", "policy", "detector", "auto", "alpha", "auroc",
    "auroc_length_controlled", "average_precision", "n_misleading", "n_removed", "precision",
    "recall", "pcr_before", "pcr_after", "pcr_oracle", "gap_recovered", "seconds", "derive_seconds",
]


@pytest.fixture(scope="module")
def error_kind_run(tmp_path_factory):
    # The linear policy keeps the study's full derivations to seconds.
    out = tmp_path_factory.mktemp("reproduce-errors")
    result = CliRunner().invoke(cli, ["reproduce", "--quick", "--regime", "iid", "--policy",
                                      "linear", "--detector", "paper", "--errors", "glitch",
                                      "--quiet", "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


def test_errors_adds_the_error_kind_section_figure_and_csv(error_kind_run):
    out = error_kind_run
    table = pd.read_csv(out / "error_kinds.csv")
    assert list(table.columns) == ERROR_KIND_COLUMNS
    assert len(table) == 2 * len(STUDY_DETECTORS)  # shares 8 % and 32 %, each detector
    assert set(table["regime"]) == {"iid"} and set(table["errors"]) == {"glitch"}
    assert list(table["share"].drop_duplicates()) == [0.08, 0.32]
    markdown = (out / "report.md").read_text()
    section = markdown[markdown.index("## Error kinds"):markdown.index("## Derivations")]
    assert section.count("| iid | glitch |") == len(table)
    assert (out / "figures" / "error_kinds.png").exists()
    assert "figures/error_kinds.png" in section
    saved = json.loads((out / "results.json").read_text())
    assert saved["meta"]["error_kinds"] == ["glitch"]
    assert "--errors glitch" in saved["meta"]["command"]
    assert len(saved["error_kind_table"]) == len(table)


def test_the_error_kind_table_is_the_studys_for_the_runs_seed_and_policy(error_kind_run):
    table = pd.read_csv(error_kind_run / "error_kinds.csv")
    paper = table[table["detector"] == "paper"].reset_index(drop=True)
    again = error_kind_table(("iid",), ("glitch",), detectors=("paper",), small=True, seed=0,
                             policy="linear")
    timings = ["seconds", "derive_seconds"]
    pd.testing.assert_frame_equal(paper.drop(columns=timings), again.drop(columns=timings),
                                  check_dtype=False)


@pytest.mark.parametrize("errors, regime, message", [
    ("glitch,nope", "iid", "--errors: unknown error kind 'nope'; expected one or more of glitch"),
    ("lag", "iid", "--errors: error kind 'lag' needs"),
    (",", "both", "--errors: no error kind"),
])
def test_errors_the_study_cannot_run_are_refused_in_one_line(tmp_path, errors, regime, message):
    out = tmp_path / "out"
    result = CliRunner().invoke(cli, ["reproduce", "--quick", "--regime", regime, "--errors",
                                      errors, "--out", str(out)])
    assert result.exit_code == 2
    assert result.stderr.startswith(f"demoscrub: error: {message}")
    assert result.stderr.count("\n") == 1
    assert not out.exists()


def test_compare_policies_adds_the_policies_without_gradients_to_the_error_kind_study(tmp_path):
    """Each policy is judged against its own oracle: its rows equal the study run for it alone."""
    result = CliRunner().invoke(cli, ["reproduce", "--quick", "--regime", "iid", "--policy",
                                      "linear", "--detector", "paper", "--errors", "glitch",
                                      "--compare-policies", "--quiet", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    table = pd.read_csv(tmp_path / "error_kinds.csv")
    pairs = list(dict.fromkeys(zip(table["policy"], table["detector"], strict=True)))
    linear = [("linear", name) for name in table.query("policy == 'linear'")["detector"].unique()]
    assert pairs == [*linear, ("knn", "knn-shapley"), ("forest", "cv-residual")]
    sizes = table.groupby("policy").size().to_dict()
    assert sizes == {"linear": 2 * len(STUDY_DETECTORS), "knn": 2, "forest": 2}
    knn = table[table["policy"] == "knn"].reset_index(drop=True)
    alone = error_kind_table(("iid",), ("glitch",), detectors=("knn-shapley",), small=True,
                             seed=0, policy="knn")
    timings = ["seconds", "derive_seconds"]
    pd.testing.assert_frame_equal(knn.drop(columns=timings), alone.drop(columns=timings),
                                  check_dtype=False)
    markdown = (tmp_path / "report.md").read_text()
    section = markdown[markdown.index("## Error kinds"):markdown.index("## Derivations")]
    assert "| iid | glitch | 8% | knn | knn-shapley |" in section
    assert "forest with cv-residual" in section
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["meta"]["compared_policies"] == ["forest", "knn"]
    assert "--compare-policies" in saved["meta"]["command"]


def test_compare_policies_without_error_kinds_is_refused_in_one_line(tmp_path):
    result = CliRunner().invoke(cli, ["reproduce", "--quick", "--compare-policies", "--out",
                                      str(tmp_path)])
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "--compare-policies" in lines[0] and "--errors" in lines[0]
    assert "Traceback" not in result.output
    assert not tmp_path.joinpath("report.md").exists()
