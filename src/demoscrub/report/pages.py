"""The reproduction's pages: report.md and report.html (figures embedded), and results.json.

The page is built once as a list of blocks (headings, paragraphs, tables of formatted strings,
pictures) by pure functions of the results; two small renderers turn it into Markdown and HTML.
Every number on the page comes from the results; the paper's numbers appear beside them only in
columns and sentences labelled as the paper's.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from demoscrub.atomic import all_or_nothing
from demoscrub.experiments.error_kinds import LEAST_GAP, PAPER_ALPHA
from demoscrub.experiments.results import RegimeResult
from demoscrub.metrics import COVARIATE_SHIFT_AUC
from demoscrub.report import figures
from demoscrub.serial import jsonable

Results = Mapping[str, RegimeResult]

#: The paper's numbers (its private data), shown beside ours and labelled as the paper's.
PAPER_TABLE_III = {0.0: 82.13, 0.05: 83.84, 0.10: 84.09, 0.15: 83.02, 0.20: 81.92,
                   **{round(0.05 * i, 2): 75.24 for i in range(5, 11)}}
PAPER_R_8 = 0.21
PAPER_TABLE_IV = {"00": 0.63, "02": 0.64, "04": 0.68, "08": 0.71, "16": 0.75, "32": 0.77}
PAPER_PCR_GAIN_32 = 19.30


@dataclass(frozen=True)
class Heading:
    text: str
    level: int = 2


@dataclass(frozen=True)
class Paragraph:
    text: str


@dataclass(frozen=True)
class Table:
    frame: pd.DataFrame
    caption: str


@dataclass(frozen=True)
class Picture:
    name: str
    caption: str


Block = Heading | Paragraph | Table | Picture


# ---------------------------------------------------------------------------------------------
# Formatting


def fmt(value, digits: int = 2) -> str:
    """A number for a table: fixed digits, '–' for missing values."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    if isinstance(value, bool | np.bool_):
        return "yes" if value else "no"
    if isinstance(value, int | np.integer):
        return str(int(value))
    return f"{float(value):.{digits}f}"


def sci(value) -> str:
    return "–" if value is None else f"{float(value):.2e}"


def percent(value) -> str:
    return "–" if value is None else f"{100 * float(value):.0f}%"


def set_label(tag: str) -> str:
    return figures.set_label(tag)


# ---------------------------------------------------------------------------------------------
# Tables (DataFrames of formatted strings)


def headline(results: Results) -> pd.DataFrame:
    """What ``make demo`` prints: per regime and set, test PCR before, after (alpha 0.10) and
    with the misleading demonstrations removed by hand, the gap recovered, detection AUROC."""
    rows = []
    for regime, result in results.items():
        for tag, s in result.sets.items():
            rows.append({
                "regime": regime,
                "set": set_label(tag),
                "PCR before": fmt(s.before.pcr, 1),
                "PCR after": fmt(s.after.pcr, 1),
                "PCR oracle": fmt(s.oracle.pcr, 1),
                "gap recovered": percent(s.gap_recovered_pcr),
                "AUROC": fmt(s.detection.auroc, 3),
                "removed": fmt(s.after.n_removed),
            })
    return pd.DataFrame(rows)


def chosen_alpha_lines(results: Results) -> list[str]:
    """One line per regime: the alpha chosen without the test set, against hindsight."""
    lines = []
    for regime, result in results.items():
        sel = result.alpha_selection
        best = ", ".join(f"{a:.2f}" for a in sel.best_alphas)
        lines.append(
            f"{regime}: chosen alpha {sel.alpha:.2f} (reference split, no test data) -> "
            f"test PCR {sel.test_pcr_chosen:.1f} on {set_label(result.table_iii_set)}; "
            f"best in hindsight {best} -> {sel.test_pcr_best:.1f}; "
            f"the paper's 0.10 -> {sel.test_pcr_paper_alpha:.1f}"
        )
    return lines


def headline_text(results: Results) -> str:
    """The headline as plain text for a terminal."""
    table = headline(results).to_string(index=False)
    return table + "\n\n" + "\n".join(chosen_alpha_lines(results)) + "\n"


def headline_json(results: Results) -> dict:
    """The headline's numbers, unformatted, for ``--json``."""
    out = {}
    for regime, result in results.items():
        sel = result.alpha_selection
        out[regime] = {
            "sets": {
                tag: {
                    "pcr_before": s.before.pcr,
                    "pcr_after": s.after.pcr,
                    "pcr_oracle": s.oracle.pcr,
                    "gap_recovered": s.gap_recovered_pcr,
                    "auroc": s.detection.auroc,
                    "n_removed": s.after.n_removed,
                }
                for tag, s in result.sets.items()
            },
            "chosen_alpha": sel.alpha,
            "best_alphas": sel.best_alphas,
            "test_pcr_chosen": sel.test_pcr_chosen,
            "test_pcr_best": sel.test_pcr_best,
        }
    return out


def table_iii(result: RegimeResult) -> pd.DataFrame:
    rows = result.table_iii
    return pd.DataFrame({
        "alpha": [f"{row.alpha:.2f}" for row in rows],
        "removed": [fmt(row.n_removed) for row in rows],
        "misleading removed": [fmt(row.n_misleading_removed) for row in rows],
        "r after": [fmt(row.r_after, 3) for row in rows],
        "PCR": [fmt(row.pcr, 2) for row in rows],
        "MSE": [fmt(row.mse, 4) for row in rows],
        "paper's PCR": [fmt(PAPER_TABLE_III.get(round(row.alpha, 2)), 2) for row in rows],
    })


def influence_table(results: Results) -> pd.DataFrame:
    rows = []
    for regime, result in results.items():
        for tag, s in result.sets.items():
            n_mis = s.n_misleading
            rows.append({
                "regime": regime, "set": set_label(tag), "r": fmt(s.r, 3),
                "negative": fmt(s.n_negative),
                "misleading": fmt(n_mis),
                "misleading with I < 0": fmt(s.negative_misleading) if n_mis else "–",
                "share": percent(s.negative_misleading / n_mis) if n_mis else "–",
                "Spearman |I| vs angle error": fmt(s.angle_error_spearman, 3),
            })
    return pd.DataFrame(rows)


def improvement_table(results: Results) -> pd.DataFrame:
    rows = []
    for regime, result in results.items():
        for tag, s in result.sets.items():
            rows.append({
                "regime": regime, "set": set_label(tag),
                "PCR before": fmt(s.before.pcr), "after": fmt(s.after.pcr),
                "oracle": fmt(s.oracle.pcr),
                "PCR gap recovered": percent(s.gap_recovered_pcr),
                "MSE before": fmt(s.before.mse, 4), "after ": fmt(s.after.mse, 4),
                "oracle ": fmt(s.oracle.mse, 4),
                "MSE gap recovered": percent(s.gap_recovered_mse),
                "test errors lower": percent(s.test_errors_lower),
            })
    return pd.DataFrame(rows)


def covariate_table(results: Results) -> pd.DataFrame:
    rows = []
    for regime, result in results.items():
        for tag, s in result.sets.items():
            shift = s.covariate_shift
            rows.append({
                "regime": regime, "improved set": set_label(tag),
                "AUC (normalised key joints)": fmt(shift.auc, 3),
                f"< {COVARIATE_SHIFT_AUC:.2f}": fmt(shift.no_shift),
                "AUC (raw pixels)": fmt(shift.auc_pixels, 3),
                "paper's AUC": fmt(PAPER_TABLE_IV.get(tag), 2),
            })
    return pd.DataFrame(rows)


def detection_table(results: Results) -> pd.DataFrame:
    rows = []
    for regime, result in results.items():
        for tag, s in result.sets.items():
            if not s.n_misleading:
                continue
            d = s.detection
            rows.append({
                "regime": regime, "set": set_label(tag), "AUROC": fmt(d.auroc, 3),
                "average precision": fmt(d.average_precision, 3),
                "removed (alpha 0.10)": fmt(d.n_removed),
                "misleading among removed": percent(d.precision),
                "misleading removed (recall)": percent(d.recall),
            })
    return pd.DataFrame(rows)


def baselines_table(results: Results) -> pd.DataFrame:
    rows = []
    for regime, result in results.items():
        for tag, s in result.sets.items():
            d = s.detection
            rows.append({
                "regime": regime, "set": set_label(tag), "method": "Algorithm 1 (alpha 0.10)",
                "removed": fmt(s.after.n_removed), "PCR": fmt(s.after.pcr),
                "MSE": fmt(s.after.mse, 4), "AUROC": fmt(d.auroc, 3),
                "precision": percent(d.precision), "recall": percent(d.recall),
            })
            for baseline in result.baselines[tag]:
                outcome, d = baseline.outcome, baseline.detection
                rows.append({
                    "regime": regime, "set": set_label(tag), "method": baseline.method,
                    "removed": fmt(outcome.n_removed), "PCR": fmt(outcome.pcr),
                    "MSE": fmt(outcome.mse, 4), "AUROC": fmt(d.auroc, 3),
                    "precision": percent(d.precision), "recall": percent(d.recall),
                })
    return pd.DataFrame(rows)


def fidelity_table(results: Results) -> pd.DataFrame:
    rows = []
    for regime, result in results.items():
        f = result.fidelity
        for variant, retraining in (("plain", f.plain), ("proximal", f.proximal)):
            rows.append({
                "regime": regime, "retraining": variant, "sample": fmt(len(f.rows)),
                "iterations": fmt(f.iterations),
                "Pearson": fmt(retraining.pearson, 3),
                "Spearman": fmt(retraining.spearman, 3),
                "same sign": percent(retraining.sign_agreement),
            })
    return pd.DataFrame(rows)


def selection_table(results: Results) -> pd.DataFrame:
    rows = []
    for regime, result in results.items():
        sel = result.alpha_selection
        test_pcr = {row.alpha: row.pcr for row in result.table_iii}
        for row in sel.table.itertuples():
            rows.append({
                "regime": regime, "alpha": f"{row.alpha:.2f}",
                "removed (influence on half the reference set)": fmt(int(row.n_removed)),
                "validation loss": fmt(row.validation_loss, 5),
                "chosen": "yes" if row.alpha == sel.alpha else "",
                "test PCR (hindsight)": fmt(test_pcr[row.alpha], 2),
            })
    return pd.DataFrame(rows)


def derivation_table(results: Results) -> pd.DataFrame:
    rows = []
    for regime, result in results.items():
        for tag, s in result.sets.items():
            d, inf = s.derivation, s.influence_diagnostics
            rows.append({
                "regime": regime, "set": set_label(tag), "L-BFGS iterations": fmt(d.iterations),
                "train loss": fmt(d.train_loss, 4), "|gradient|": sci(d.grad_norm),
                "solver": str(inf.get("solver", "–")),
                "damping": sci(inf.get("damping")),
                "solver iterations": fmt(inf.get("solver_iterations")),
            })
    return pd.DataFrame(rows)


def formatted_study(frame: pd.DataFrame) -> pd.DataFrame:
    """The detection study's numbers as strings: shares as percentages, PCR to one decimal,
    seconds whole, other fractions to three decimals, undefined values (None, NaN) as '–'."""
    def column(name: str, values: pd.Series) -> list[str]:
        if not pd.api.types.is_numeric_dtype(values):
            # A column of None only (AUROC without misleading demonstrations) is not numeric.
            return ["–" if v is None else str(v) for v in values]
        if name == "share":
            return [percent(v) for v in values]
        if name.startswith("pcr"):
            return [fmt(v, 1) for v in values]
        if name == "seconds":
            return [fmt(v, 0) for v in values]
        return [fmt(v, 3) for v in values]

    return pd.DataFrame({name: column(name, frame[name]) for name in frame.columns})


#: The error-kind table's columns on the page, before the recall of each kind in a mixture.
ERROR_KIND_COLUMNS = (
    "regime", "errors", "share", "policy", "detector", "alpha", "auroc", "auroc_length_controlled",
    "average_precision", "n_misleading", "n_removed", "precision", "recall", "pcr_before",
    "pcr_after", "pcr_oracle", "gap_recovered",
)


def error_kind_rows(table: pd.DataFrame) -> pd.DataFrame:
    """The error-kind study for the page, formatted as :func:`formatted_study`: ``auto``'s rows
    name the candidate it chose, and the recall of each kind appears where a mixture has it."""
    recalls = [c for c in table.columns if c.startswith("recall_") and table[c].notna().any()]
    named = [f"auto ({name})" if auto else name
             for name, auto in zip(table["detector"], table["auto"], strict=True)]
    shown = table.assign(detector=named)
    return formatted_study(shown[[*ERROR_KIND_COLUMNS, *recalls, "seconds"]])


# ---------------------------------------------------------------------------------------------
# Sentences computed from the results


def comparison_sentences(results: Results) -> list[str]:
    """How each regime's results compare with the shape of the paper's, in numbers."""
    out = []
    for regime, result in results.items():
        sets = result.sets
        corrupted = [t for t in sets if sets[t].n_misleading]
        rises = sum(sets[t].after.pcr > sets[t].before.pcr for t in sets)
        drops = sum(sets[t].after.mse < sets[t].before.mse for t in sets)
        negative_share = {t: sets[t].negative_misleading / sets[t].n_misleading
                          for t in corrupted}
        low = [negative_share[t] for t in corrupted if sets[t].share <= 0.08]
        high = [negative_share[t] for t in corrupted if sets[t].share > 0.08]
        sweep = result.table_iii
        best = max(sweep, key=lambda row: row.pcr)
        last = corrupted[-1]
        gain = sets[last].after.pcr - sets[last].before.pcr
        below = sum(sets[t].covariate_shift.no_shift for t in sets)
        out.append(
            f"{regime}: PCR rises after improvement on {rises} of {len(sets)} training sets and "
            f"MSE drops on {drops} (the paper: all six for both). At {set_label(last)} the gain "
            f"is {gain:+.2f} points (the paper: +{PAPER_PCR_GAIN_32:.2f}). "
            f"{_span(low)} of the misleading demonstrations have negative influence at 2-8 % "
            f"and {_span(high)} at 16-32 % (the paper: all at 2-8 %, some positive at 16-32 %). "
            f"{set_label(result.table_iii_set)} has r = {sweep[0].r_before:.3f} (the "
            f"paper: {PAPER_R_8}); its best alpha is {best.alpha:.2f} with PCR "
            f"{best.pcr:.2f} (the paper: 0.10, 84.09), and no removal gives "
            f"{sets[result.table_iii_set].before.pcr:.2f} (the paper: 75.24). "
            f"{below} of {len(sets)} improved sets pass the covariate-shift check "
            f"(the paper: all six)."
        )
    return out


def residual_r_sentence(results: Results, detector: str) -> str:
    """r of a residual detector: the share of the distance from the outlier tolerance that lies
    beyond it, measured on every training set."""
    parts = []
    for regime, result in results.items():
        values = ", ".join(f"{set_label(tag)} {s.r:.2f}" for tag, s in result.sets.items())
        clean = result.sets.get("00")
        note = (f" (alpha 0.10 removes {clean.after.n_removed} of {clean.n_train} "
                "demonstrations of the clean set)") if clean else ""
        parts.append(f"{regime}: {values}{note}")
    chosen = (" (the residual candidate it chose on a held-out half of the reference set)"
              if detector == "auto" else "")
    return (
        f"r with the {detector} detector{chosen}: its scores are tau - L(z_n), the outlier "
        "tolerance tau "
        "minus the demonstration's loss, so r is the share of the total distance from tau that "
        "lies beyond it (docs/detectors.md). Correct demonstrations with Gaussian errors give r "
        "near 0.01, so a clean set is kept nearly whole at alpha 0.10; every misleading "
        "demonstration adds its excess loss. Measured r: " + "; ".join(parts) + "."
    )


def _span(shares: Sequence[float]) -> str:
    low, high = percent(min(shares)), percent(max(shares))
    return low if low == high else f"{low}-{high}"


def balance_sentence(results: Results) -> str:
    """What r measures with the run's detector: for the paper's influence why it sits near 0.5,
    with the measured balance of the influences; for a residual detector its values."""
    detector = next(iter(results.values())).detector
    if detector != "paper":
        return residual_r_sentence(results, detector)
    balances = [s.influence_balance for r in results.values() for s in r.sets.values()]
    clean = {regime: r.sets["00"] for regime, r in results.items() if "00" in r.sets}
    removed = "; ".join(f"{regime}: {s.after.n_removed} of {s.n_train}"
                        for regime, s in clean.items())
    return (
        "Why r is near 0.5 here, not the paper's 0.21: at a minimum of the training objective the "
        "per-demonstration gradients sum to -N l2 theta_hat (almost zero), so the influences sum "
        "to -l2 grad L_ref^T H^-1 theta_hat, almost zero too: positive and negative influence "
        f"balance. Measured: sum I_n / sum |I_n| lies between {min(balances):+.3f} and "
        f"{max(balances):+.3f} over the training sets, and r = (1 - that) / 2. An r of 0.21 "
        "needs influences that sum clearly above zero, which a policy at a stationary point of "
        "its training loss does not give; the paper's policy was presumably stopped short of "
        "one. So Algorithm 1 removes demonstrations at every alpha below r, the clean set "
        f"included (at alpha 0.10, {removed}), and Table III has no run of alphas without "
        "removal."
    )


# ---------------------------------------------------------------------------------------------
# The page


FIGURES: tuple[tuple[str, Callable[[RegimeResult], Figure], str], ...] = (
    ("table3_alpha", lambda r: figures.alpha_figure(r, PAPER_TABLE_III),
     "Table III as a curve: test PCR of the improved set at each alpha, the paper's beside it."),
    ("fig3_influence", figures.influence_figure,
     "Fig. 3: influence of every training demonstration; red: misleading."),
    ("fig4_angle_error", figures.angle_error_figure,
     "Fig. 4: |negative influence| of each misleading demonstration against its angle error."),
    ("fig5_pcr", lambda r: figures.improvement_figure(r, "pcr"),
     "Fig. 5: test PCR before and after improvement (alpha 0.10), beside the oracle."),
    ("fig6_mse", lambda r: figures.improvement_figure(r, "mse"),
     "Fig. 6: test MSE before and after improvement (alpha 0.10), beside the oracle."),
    ("fig7_test_errors", figures.test_errors_figure,
     "Fig. 7: each test demonstration's error before (x) and after (y); below the diagonal = "
     "lower after; dashed: the PCR threshold 0.5 rad."),
    ("fig8_imitation", figures.imitation_figure,
     "Fig. 8: random test poses: the performer's key joints, and the Nao posed by the "
     "teacher's angles, the corrupted set's policy and the improved set's policy."),
    ("gallery", figures.gallery_figure,
     "The most negative training demonstrations, for the teacher to look at."),
    ("baselines", figures.baselines_figure,
     "Test PCR of Algorithm 1 and the comparison strategies."),
    ("fidelity", figures.fidelity_figure,
     "Predicted influence against actual leave-one-out retraining."),
)


FIGURE_DPI = 90


#: The picture of the detector study (one for all regimes).
DETECTORS_FIGURE = "detectors"
#: The picture and the table file of the error-kind study (one of each for all regimes).
ERROR_KINDS_FIGURE = "error_kinds"
ERROR_KINDS_CSV = "error_kinds.csv"


def figure_name(name: str, regime: str) -> str:
    return f"{name}_{regime}"


def build_page(results: Results, meta: Mapping,
               detector_table: pd.DataFrame | None = None,
               error_kind_table: pd.DataFrame | None = None) -> list[Block]:
    """The report as blocks. ``meta`` holds the command line and seconds; pictures are referred
    to by name (``figures/<name>.png``)."""
    regimes = list(results)
    any_result = results[regimes[0]]
    settings = any_result.settings
    sizes = any_result.sizes

    def pictures(name: str, caption: str) -> list[Block]:
        return [Picture(figure_name(name, r), f"{caption} ({r})") for r in regimes]

    captions = {name: caption for name, _, caption in FIGURES}
    blocks: list[Block] = [
        Heading("demoscrub reproduce: the paper's experiments on the generated Nao benchmark", 1),
        Paragraph(
            f"Command: {meta['command']}. Regimes: {', '.join(regimes)}; policy "
            f"{any_result.policy}; detector {any_result.detector}; seed "
            f"{any_result.seed}; sets of {sizes.train} training, {sizes.reference} "
            f"reference and {sizes.test} test demonstrations. Ran in "
            f"{meta['seconds']:.0f} s. Every number below was computed by this run; the paper's "
            "numbers (its private data) appear only in columns and sentences marked as the "
            "paper's."
        ),
        Paragraph(
            f"Trainings: each training set's policy is derived from seeded initial weights by "
            f"full-batch L-BFGS capped at {settings.base_iter} iterations (no Newton polish). "
            f"Every other training (improved sets, oracles, baselines, the alpha sweep and "
            f"selection) is evaluation-only: it starts from the same set's derived policy and "
            f"runs {settings.refit_iter} L-BFGS iterations on the kept demonstrations; a "
            f"removal set is trained once however many alphas give it. "
            + " ".join(f"{r}: {results[r].trainings} trainings." for r in regimes)
        ),
        Heading("Headline"),
        Table(headline(results), "Test PCR (%) before and after improvement (Algorithm 1, "
              "alpha 0.10), the oracle (misleading demonstrations removed by hand), the share "
              "of the oracle's gain recovered, and the AUROC of negative influence as a "
              "detector of the misleading demonstrations."),
        *[Paragraph(line) for line in chosen_alpha_lines(results)],
        Heading("Against the paper's shape"),
        *[Paragraph(line) for line in comparison_sentences(results)],
        Paragraph(balance_sentence(results)),
        Heading("Table III: alpha sweep"),
    ]
    for regime in regimes:
        result = results[regime]
        blocks.append(Table(table_iii(result), f"{regime}: Algorithm 1 on "
                            f"{set_label(result.table_iii_set)} at each alpha; r of the set = "
                            f"{result.table_iii[0].r_before:.3f} (the paper's: "
                            f"{PAPER_R_8}). The paper's PCR column is its Table III."))
    blocks += pictures("table3_alpha", captions["table3_alpha"])
    blocks += [
        Heading("Fig. 3 and 4: influence of the demonstrations"),
        Table(influence_table(results), "r (eq. 12) per training set, how many demonstrations "
              "have negative influence, how many misleading ones do, and Fig. 4's Spearman "
              "correlation of |negative influence| with the angle error."),
        *pictures("fig3_influence", captions["fig3_influence"]),
        *pictures("fig4_angle_error", captions["fig4_angle_error"]),
        Heading("Fig. 5, 6 and 7: before and after improvement"),
        Table(improvement_table(results), "Test PCR (%) and MSE (rad^2) before, after (alpha "
              "0.10) and for the oracle; gap recovered = (after - before) / (oracle - before), "
              "left out when the oracle is within 1 PCR point of before; test errors lower = "
              "share of test demonstrations whose error dropped."),
        *pictures("fig5_pcr", captions["fig5_pcr"]),
        *pictures("fig6_mse", captions["fig6_mse"]),
        *pictures("fig7_test_errors", captions["fig7_test_errors"]),
        Heading("Table IV: covariate shift"),
        Paragraph(
            "The paper's check (SVM, 80/20 split, AUC-ROC; below 0.80 means no covariate shift) "
            "between each improved training set and the test set. It is run on the "
            "shoulder-normalised key joints the policy reads "
            "(demoscrub.policies.nao_imitation.normalise_keypoints): in the sessions regime the "
            "raw pixels mostly tell the other sessions' camera set-ups apart, which the policy "
            "normalises away. The raw-pixel AUC is shown for comparison."
        ),
        Table(covariate_table(results), "Covariate-shift AUC of each improved set; the "
              "paper's column is its Table IV."),
        Heading("Fig. 8: imitation"),
        *pictures("fig8_imitation", captions["fig8_imitation"]),
        Heading("Gallery of the most negative demonstrations"),
        *pictures("gallery", captions["gallery"]),
        Heading("Detection quality"),
        Table(detection_table(results), "Negative influence as a detector of the misleading "
              "demonstrations: AUROC and average precision of -I_n, and how the removal of "
              "Algorithm 1 at alpha 0.10 splits into misleading and normal demonstrations."),
        Heading("Baselines"),
        Paragraph(
            "Each strategy removes demonstrations from the same training set and is retrained "
            "the same way: random removal of Algorithm 1's count (seeded), removal of the "
            "demonstrations with the highest training loss under the derived policy (same "
            f"count), removal of every negative one, and a {settings.residual_folds}-fold "
            f"cross-validated {settings.residual_neighbours}-nearest-neighbour residual "
            "detector on the policy's input features, folds grouped by episode (same count)."
        ),
        Table(baselines_table(results), "Handling strategies: test PCR and MSE after removal "
              "and retraining; AUROC of the strategy's ranking score; precision and recall of "
              "its removal for the misleading demonstrations."),
        *pictures("baselines", captions["baselines"]),
        Heading("Influence fidelity"),
        Paragraph(
            f"For {settings.fidelity_size} demonstrations of the alpha-sweep set (two fifths "
            "the most negative, one fifth the most positive, the rest random), the policy is "
            f"retrained without each, warm started from theta_hat, {settings.fidelity_iter} "
            "L-BFGS iterations, and so is a control on the full set; actual = L_ref(without "
            "z_n) - L_ref(control). Plain retraining is what a practitioner would do; proximal "
            "retraining adds the influence solve's damping as a pull towards theta_hat, which is "
            "the objective the damped influence approximates."
        ),
        Table(fidelity_table(results), "Predicted I_n against actual leave-one-out changes of "
              "the reference loss."),
        *pictures("fidelity", captions["fidelity"]),
        Heading("Choosing alpha without the test set"),
        Paragraph(
            "The reference set is split by episode into halves: the influence is computed on "
            "one, and each alpha's improved policy is scored by its loss on the other; the "
            "alpha with the lowest validation loss is chosen (ties: the largest, which removes "
            "least) and applied to the influence on the whole reference set. The test PCR "
            "column is Table III's, for comparison only: the rule never sees it."
        ),
        *[Paragraph(line) for line in chosen_alpha_lines(results)],
        Table(selection_table(results), "The alpha selection rule's candidates."),
    ]
    if detector_table is not None:
        blocks += [
            Heading("Detectors x regimes x corruption levels"),
            Table(formatted_study(detector_table), "The detection study of "
                  "demoscrub.experiments.detection.detector_table, run on the small sets (720 "
                  "training demonstrations) because its trainings are full derivations: "
                  "AUROC and average precision of each detector, Algorithm 1 at alpha 0.10 on "
                  "its scores, and the test PCR before, after and for the oracle."),
            Picture(DETECTORS_FIGURE, "The detection study: AUROC per detector, and the test "
                    "PCR after Algorithm 1 on each detector's scores against the oracle (line) "
                    "and the corrupted set (dashed)."),
        ]
    elif meta.get("detector_study") == "skipped":
        blocks.append(Paragraph("The detectors x regimes x corruption levels table "
                                "(demoscrub.experiments.detection) is part of the full run, not "
                                "of --quick."))
    if error_kind_table is not None:
        blocks += error_kind_section(error_kind_table)
    blocks += [
        Heading("Derivations and influence computations"),
        Table(derivation_table(results), "Each base policy's derivation and its influence "
              "solve."),
        Paragraph("Seconds per stage, wall-clock (CPU seconds of the regime's process, which "
                  "show the work when other programs share the cores): " + "; ".join(
                      f"{r}: " + ", ".join(
                          f"{k} {v:.0f} ({results[r].cpu_seconds[k]:.0f})"
                          for k, v in results[r].seconds.items())
                      for r in regimes) + "."),
    ]
    return blocks


def error_kind_section(table: pd.DataFrame) -> list[Block]:
    """The error-kind study: what was run, the table (also in ``error_kinds.csv``), the figure."""
    shares = ", ".join(percent(share) for share in dict.fromkeys(table["share"]))
    detectors = ", ".join(dict.fromkeys(
        f"{policy} with {'auto' if auto else name}"
        for policy, name, auto in zip(table["policy"], table["detector"], table["auto"],
                                      strict=True)))
    return [
        Heading("Error kinds"),
        Paragraph(
            "Curation judged by the policy it produces, per kind of recording error "
            "(demoscrub.experiments.error_kinds.error_kind_table; docs/benchmark.md describes "
            "the kinds), on the small sets (720 training demonstrations) because its trainings "
            f"are full derivations. Each kind alone and, with several, all of a regime's kinds "
            f"mixed, at {shares} misleading: {detectors}. Algorithm 1 removes at the "
            f"alpha auto chose (the others: {PAPER_ALPHA:.2f}) and the same kind of policy is "
            "derived again on what is kept; its oracle is that policy derived without exactly "
            "the misleading demonstrations."
        ),
        Table(error_kind_rows(table), "AUROC and average precision of each detector's scores "
              "for the misleading demonstrations; auroc_length_controlled: the AUROC within "
              "groups of equal episode length (0.5 for a score that only sees length); "
              "n_removed, and the precision and recall of the removal; test PCR (%) before, "
              "after and for the oracle; gap_recovered = (after - before) / (oracle - before), "
              f"'–' when the oracle is within {LEAST_GAP:g} PCR points of before; recall_<kind>: "
              f"the share of that kind's misleading demonstrations removed, in a mixture. All "
              f"columns, unformatted: {ERROR_KINDS_CSV}."),
        Picture(ERROR_KINDS_FIGURE, "The error-kind study per regime: AUROC of each detector "
                "(dashed: chance), and the share of the PCR gap recovered (1: the oracle, 0: "
                "the corrupted set; no bar: the gap is too small to share)."),
    ]


# ---------------------------------------------------------------------------------------------
# Renderers


def markdown_table(frame: pd.DataFrame) -> str:
    def cells(values) -> str:
        return "| " + " | ".join(str(v).replace("|", "\\|") for v in values) + " |"

    rule = "|" + "|".join("---" for _ in frame.columns) + "|"
    return "\n".join([cells(frame.columns), rule,
                      *(cells(row) for row in frame.itertuples(index=False))])


def render_markdown(blocks: Sequence[Block]) -> str:
    """The page as Markdown; pictures link to ``figures/<name>.png``."""
    parts = []
    for block in blocks:
        if isinstance(block, Heading):
            parts.append("#" * block.level + " " + block.text)
        elif isinstance(block, Paragraph):
            parts.append(block.text)
        elif isinstance(block, Table):
            parts.append(f"*{block.caption}*\n\n{markdown_table(block.frame)}")
        else:
            parts.append(f"![{block.caption}](figures/{block.name}.png)\n\n*{block.caption}*")
    return "\n\n".join(parts) + "\n"


STYLE = """body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:.5em 0 1.5em;font-size:.85em}
th,td{border:1px solid #bbb;padding:.2em .5em;text-align:right}th{background:#eee}
td:first-child,td:nth-child(2),td:nth-child(3){text-align:left}
caption{caption-side:top;text-align:left;font-style:italic;padding:.3em 0}
figure{margin:1em 0}img{max-width:100%}figcaption{font-style:italic;font-size:.9em}"""


def render_html(blocks: Sequence[Block], images: Mapping[str, bytes]) -> str:
    """The page as one HTML file with every picture embedded as a base64 PNG."""
    esc = html.escape
    parts = []
    for block in blocks:
        if isinstance(block, Heading):
            parts.append(f"<h{block.level}>{esc(block.text)}</h{block.level}>")
        elif isinstance(block, Paragraph):
            parts.append(f"<p>{esc(block.text)}</p>")
        elif isinstance(block, Table):
            head = "".join(f"<th>{esc(str(c))}</th>" for c in block.frame.columns)
            rows = "".join(
                "<tr>" + "".join(f"<td>{esc(str(v))}</td>" for v in row) + "</tr>"
                for row in block.frame.itertuples(index=False)
            )
            parts.append(f"<table><caption>{esc(block.caption)}</caption><thead><tr>{head}"
                         f"</tr></thead><tbody>{rows}</tbody></table>")
        else:
            data = base64.b64encode(images[block.name]).decode("ascii")
            parts.append(f'<figure><img alt="{esc(block.caption)}" '
                         f'src="data:image/png;base64,{data}"><figcaption>{esc(block.caption)}'
                         "</figcaption></figure>")
    title = esc(blocks[0].text) if blocks and isinstance(blocks[0], Heading) else "report"
    return (f"<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>{title}</title>"
            f"<style>{STYLE}</style></head><body>\n" + "\n".join(parts) + "\n</body></html>\n")


# ---------------------------------------------------------------------------------------------
# The shell: files


def _png(figure: Figure) -> bytes:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=FIGURE_DPI)
    return buffer.getvalue()


def render_figures(result: RegimeResult) -> dict[str, bytes]:
    """Every figure of one regime's results as PNG bytes, by picture name."""
    return {figure_name(name, result.regime): _png(draw(result)) for name, draw, _ in FIGURES}


def write_report(
    out_dir: str | Path, results: Results, meta: Mapping,
    images: Mapping[str, bytes], detector_table: pd.DataFrame | None = None,
    error_kind_table: pd.DataFrame | None = None,
) -> list[Path]:
    """Write ``report.md``, ``report.html``, ``results.json``, ``figures/*.png`` (``images``,
    from :func:`render_figures`, and the studies' figures) and, with the error-kind study,
    ``error_kinds.csv`` into ``out_dir``, all or nothing; return their paths."""
    out_dir = Path(out_dir)
    images = dict(images)
    if detector_table is not None:
        images[DETECTORS_FIGURE] = _png(figures.detectors_figure(detector_table))
    if error_kind_table is not None:
        images[ERROR_KINDS_FIGURE] = _png(figures.error_kinds_figure(error_kind_table))
    blocks = build_page(results, meta, detector_table, error_kind_table)
    payload = {"meta": meta, "headline": headline_json(results), "regimes": results}
    if detector_table is not None:
        payload["detector_table"] = detector_table
    if error_kind_table is not None:
        payload["error_kind_table"] = error_kind_table
    texts = {
        out_dir / "report.md": render_markdown(blocks),
        out_dir / "report.html": render_html(blocks, images),
        out_dir / "results.json": json.dumps(jsonable(payload), separators=(",", ":")) + "\n",
    }
    written = []
    with all_or_nothing() as staging:
        for name, data in images.items():
            path = out_dir / "figures" / f"{name}.png"
            staging.file(path).write_bytes(data)
            written.append(path)
        if error_kind_table is not None:
            path = out_dir / ERROR_KINDS_CSV
            error_kind_table.to_csv(staging.file(path), index=False)
            written.append(path)
        for path, text in texts.items():
            staging.file(path).write_text(text)
    return [*written, *texts]
