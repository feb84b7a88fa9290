"""The reproduction report: formatting, the headline, rendering, results.json and the files."""

from __future__ import annotations

import json
import re

import numpy as np
import pandas as pd
import pytest

from demoscrub.experiments import paper as ex
from demoscrub.experiments.generator import MISLEADING_SHARES, NaoBenchmark, generate_benchmark
from demoscrub.metrics import DetectionQuality
from demoscrub.report import pages
from demoscrub.serial import jsonable

TINY = ex.Settings(small=True, base_iter=20, refit_iter=3, fidelity_size=5, fidelity_iter=3,
                   residual_folds=3, poses=2, gallery=2)


def tiny_benchmark(regime: str) -> NaoBenchmark:
    bench = generate_benchmark(regime, small=True, seed=0)
    rows = np.arange(96)
    return NaoBenchmark(
        clean=bench.clean.subset(rows),
        corrupted={s: bench.corrupted[s].subset(rows) for s in MISLEADING_SHARES},
        labels={s: bench.labels[s].iloc[rows].reset_index(drop=True) for s in MISLEADING_SHARES},
        reference=bench.reference.subset(np.arange(64)), test=bench.test.subset(np.arange(48)),
        regime=regime, seed=0, truth=bench.truth[rows],
    )


@pytest.fixture(scope="module")
def results():
    return {regime: ex.run_regime(tiny_benchmark(regime), policy="linear", settings=TINY)
            for regime in ("iid", "sessions")}


@pytest.fixture(scope="module")
def written(results, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    images = {name: png for r in results.values() for name, png in pages.render_figures(r).items()}
    meta = {"command": "demoscrub reproduce <test>", "seconds": 1.0, "quick": True,
            "regimes": list(results)}
    paths = pages.write_report(out, results, meta, images)
    return out, paths, images


def test_fmt():
    assert pages.fmt(None) == "–"
    assert pages.fmt(float("nan")) == "–"
    assert pages.fmt(True) == "yes"
    assert pages.fmt(np.int64(7)) == "7"
    assert pages.fmt(1.23456, 3) == "1.235"
    assert pages.percent(0.456) == "46%"


def test_markdown_table():
    frame = pd.DataFrame({"a": ["1", "2"], "b": ["x", "y"]})
    assert pages.markdown_table(frame) == "| a | b |\n|---|---|\n| 1 | x |\n| 2 | y |"


def test_jsonable_turns_arrays_frames_dataclasses_and_nan_into_json():
    value = {1: np.array([1.0, np.nan]), "f": pd.DataFrame({"x": [np.int64(2)]}),
             "b": np.bool_(True), "t": (np.float32(0.5), None),
             "d": DetectionQuality(np.float64(0.123456789), None, 0.5, 1.0, 2, np.int64(1))}
    assert jsonable(value) == {"1": [1.0, None], "f": [{"x": 2}], "b": True, "t": [0.5, None],
                               "d": {"auroc": 0.1234568, "average_precision": None,
                                     "precision": 0.5, "recall": 1.0, "n_removed": 2,
                                     "n_misleading_removed": 1}}
    json.dumps(jsonable(value))
    assert jsonable(1 / 3, digits=None) == 1 / 3


def test_headline_has_each_set_of_each_regime(results):
    table = pages.headline(results)
    assert len(table) == 12
    iid8 = table[(table["regime"] == "iid") & (table["set"] == "Z_tr,8%")].iloc[0]
    s = results["iid"].sets["08"]
    assert iid8["PCR before"] == pages.fmt(s.before.pcr, 1)
    assert iid8["PCR oracle"] == pages.fmt(s.oracle.pcr, 1)
    assert iid8["AUROC"] == pages.fmt(s.detection.auroc, 3)
    text = pages.headline_text(results)
    assert text.count("chosen alpha") == 2


def test_headline_json_carries_the_unformatted_numbers(results):
    headline = pages.headline_json(results)
    sessions32 = results["sessions"].sets["32"]
    assert headline["sessions"]["sets"]["32"]["pcr_after"] == sessions32.after.pcr
    assert headline["iid"]["chosen_alpha"] == results["iid"].alpha_selection.alpha


def test_comparison_counts_the_sets_where_pcr_rises(results):
    sets = results["iid"].sets
    rises = sum(s.after.pcr > s.before.pcr for s in sets.values())
    sentence = pages.comparison_sentences({"iid": results["iid"]})[0]
    assert f"PCR rises after improvement on {rises} of 6" in sentence


def test_table_iii_shows_the_papers_column_beside_ours(results):
    table = pages.table_iii(results["iid"])
    assert list(table["alpha"]) == [f"{a:.2f}" for a in ex.ALPHAS]
    assert table["paper's PCR"].iloc[2] == "84.09"


def test_html_escapes_text_and_embeds_pictures():
    blocks = [pages.Heading("a < b", 1), pages.Paragraph("x & y"),
              pages.Picture("p", "caption")]
    page = pages.render_html(blocks, {"p": b"\x89PNG"})
    assert "a &lt; b" in page and "x &amp; y" in page
    assert 'src="data:image/png;base64,iVBORw=="' in page


def test_markdown_links_every_picture():
    blocks = [pages.Heading("t", 1), pages.Picture("fig", "c")]
    assert "![c](figures/fig.png)" in pages.render_markdown(blocks)


def test_report_files_hold_every_figure_and_number(written, results):
    out, paths, images = written
    assert {p.name for p in paths} >= {"report.md", "report.html", "results.json"}
    assert all(p.exists() for p in paths)
    markdown = (out / "report.md").read_text()
    linked = re.findall(r"\]\((figures/[^)]+\.png)\)", markdown)
    assert len(linked) == len(pages.FIGURES) * 2 == len(images)
    assert all((out / link).exists() for link in linked)
    html = (out / "report.html").read_text()
    assert html.count('src="data:image/png;base64,') == len(images)
    assert "figures/" not in html
    saved = json.loads((out / "results.json").read_text())
    assert saved["headline"] == jsonable(pages.headline_json(results))
    assert len(saved["regimes"]["iid"]["arrays"]["influence"]["08"]) == 96
    assert saved["regimes"]["iid"]["sets"]["08"]["after"]["n_removed"] == \
        results["iid"].sets["08"].after.n_removed
    for section in ("Table III", "Fig. 3", "Fig. 5", "Table IV", "Fig. 8", "Gallery",
                    "Detection quality", "Baselines", "Influence fidelity", "alpha without"):
        assert section in markdown


def test_detector_study_appears_when_given(results):
    study = pd.DataFrame({"detector": ["paper"], "share": [0.08], "auroc": [0.91234],
                          "pcr_after": [80.04], "seconds": [12.6]})
    meta = {"command": "c", "seconds": 1.0}
    tables = [b.frame for b in pages.build_page(results, meta, study) if isinstance(b, pages.Table)]
    assert tables[-2].to_dict("records") == [{"detector": "paper", "share": "8%",
                                              "auroc": "0.912", "pcr_after": "80.0",
                                              "seconds": "13"}]
    skipped = pages.build_page(results, {**meta, "detector_study": "skipped"})
    assert any(isinstance(b, pages.Paragraph) and "not of --quick" in b.text for b in skipped)


def test_detector_study_gets_its_table_and_figure(results, written, tmp_path):
    rows = [{"detector": name, "regime": regime, "share": share, "auroc": auroc,
             "average_precision": auroc, "r": 0.5, "n_removed": 10, "misleading_removed": 8,
             "n_misleading": 9, "pcr_before": 20.0, "pcr_after": 40.0 + 10 * auroc,
             "pcr_oracle": 55.0, "seconds": 1.0, "derive_seconds": 2.0}
            for regime in ("iid", "sessions") for share in (0.08, 0.32)
            for name, auroc in (("paper", 0.7), ("cv-residual", 0.99))]
    table = pd.DataFrame(rows)
    meta = {"command": "demoscrub reproduce <test>", "seconds": 1.0, "quick": False,
            "regimes": list(results)}
    paths = pages.write_report(tmp_path, results, meta, written[2], table)
    figure = tmp_path / "figures" / f"{pages.DETECTORS_FIGURE}.png"
    assert figure in paths and figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    markdown = (tmp_path / "report.md").read_text()
    assert "## Detectors x regimes x corruption levels" in markdown
    assert f"figures/{pages.DETECTORS_FIGURE}.png" in markdown
    assert markdown.count("| cv-residual | sessions |") == 2
    assert json.loads((tmp_path / "results.json").read_text())["detector_table"][1]["auroc"] == 0.99


def error_kind_study() -> pd.DataFrame:
    """An error-kind table as error_kind_table returns it: two kinds alone and mixed, two shares,
    the paper detector and auto (which chose cv-residual)."""
    rows = []
    for regime in ("iid", "sessions"):
        for errors in ("glitch", "mirror", "glitch+mirror"):
            for share in (0.08, 0.32):
                for name, auto, auroc in (("paper", False, 0.7), ("cv-residual", True, 0.99)):
                    row = {"regime": regime, "errors": errors, "share": share,
                           "policy": "nao-imitation", "detector": name, "auto": auto,
                           "alpha": 0.1, "auroc": auroc,
                           "auroc_length_controlled": auroc - 0.1, "average_precision": auroc,
                           "n_misleading": 58, "n_removed": 60, "precision": 0.9,
                           "recall": 0.93, "pcr_before": 20.0, "pcr_after": 40.0,
                           "pcr_oracle": 20.5 if share == 0.08 else 55.0,
                           "gap_recovered": None if share == 0.08 else 20 / 35,
                           "seconds": 1.0, "derive_seconds": 2.0}
                    if errors == "glitch+mirror":
                        row |= {"recall_glitch": 0.9, "recall_mirror": 0.5}
                    rows.append(row)
    return pd.DataFrame(rows)


def test_error_kind_rows_name_autos_choice_and_show_the_recall_of_each_kind_of_a_mixture():
    shown = pages.error_kind_rows(error_kind_study())
    assert list(shown.columns) == [*pages.ERROR_KIND_COLUMNS, "recall_glitch", "recall_mirror",
                                   "seconds"]
    first, auto32 = shown.iloc[0], shown.iloc[3]
    assert (first["detector"], first["share"], first["gap_recovered"]) == ("paper", "8%", "–")
    assert (auto32["detector"], auto32["gap_recovered"]) == ("auto (cv-residual)", "0.571")
    assert first["recall_glitch"] == "–" and shown.iloc[-1]["recall_mirror"] == "0.500"
    alone = pages.error_kind_rows(error_kind_study().query("errors == 'glitch'")
                                  .drop(columns=["recall_glitch", "recall_mirror"]))
    assert "recall_glitch" not in alone.columns


def test_error_kind_study_gets_its_section_figure_and_csv(results, written, tmp_path):
    study = error_kind_study()
    meta = {"command": "demoscrub reproduce <test>", "seconds": 1.0, "quick": True,
            "regimes": list(results)}
    paths = pages.write_report(tmp_path, results, meta, written[2], error_kind_table=study)
    figure = tmp_path / "figures" / f"{pages.ERROR_KINDS_FIGURE}.png"
    csv = tmp_path / pages.ERROR_KINDS_CSV
    assert {figure, csv} <= set(paths)
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    pd.testing.assert_frame_equal(pd.read_csv(csv), study)
    markdown = (tmp_path / "report.md").read_text()
    section = markdown[markdown.index("## Error kinds"):markdown.index("## Derivations")]
    assert section.count("| sessions | glitch+mirror |") == 4
    assert f"figures/{pages.ERROR_KINDS_FIGURE}.png" in section
    html = (tmp_path / "report.html").read_text()
    assert "<h2>Error kinds</h2>" in html
    assert html.count('src="data:image/png;base64,') == len(written[2]) + 1
    saved = json.loads((tmp_path / "results.json").read_text())["error_kind_table"]
    assert len(saved) == len(study) and saved[-1]["recall_mirror"] == 0.5


def test_the_report_is_written_all_or_nothing(results, written, tmp_path):
    class Unwritable(pd.DataFrame):
        def to_csv(self, *args, **kwargs):
            raise OSError("disk full")

    (tmp_path / "report.md").write_text("the previous report")
    meta = {"command": "c", "seconds": 1.0}
    with pytest.raises(OSError, match="disk full"):
        pages.write_report(tmp_path, results, meta, written[2],
                           error_kind_table=Unwritable(error_kind_study()))
    assert [p.name for p in tmp_path.iterdir()] == ["report.md"]
    assert (tmp_path / "report.md").read_text() == "the previous report"
