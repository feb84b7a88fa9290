"""The ``reproduce`` command: a --quick run writes the report and prints the headline."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest
from click.testing import CliRunner

from demoscrub.cli.experiments import reproduce
from demoscrub.errors import DemoscrubError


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
