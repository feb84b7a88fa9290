"""The reproduction's figures, each a function from one regime's results to a matplotlib Figure.

Figures are built on :class:`matplotlib.figure.Figure` directly (no pyplot state), so they can be
drawn in any thread or process and saved with the Agg canvas.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from demoscrub.experiments.results import RegimeResult
from demoscrub.nao.keypoints import ARM_JOINTS
from demoscrub.robot.render import draw_nao, draw_performer

NORMAL_COLOUR, MISLEADING_COLOUR = "0.55", "tab:red"
STAGE_COLOURS = {"before": "tab:gray", "after": "tab:blue", "oracle": "tab:green"}


def set_label(tag: str) -> str:
    """``"08"`` -> ``"Z_tr,8%"``; the clean set is ``"Z_tr (clean)"``."""
    return "Z_tr (clean)" if int(tag) == 0 else f"Z_tr,{int(tag)}%"


def _grid(count: int, columns: int, size: tuple[float, float]) -> tuple[Figure, list]:
    rows = -(-count // columns)
    fig = Figure(figsize=(size[0] * columns, size[1] * rows))
    axes = list(fig.subplots(rows, columns, squeeze=False).ravel())
    for ax in axes[count:]:
        ax.set_visible(False)
    return fig, axes[:count]


def influence_figure(result: RegimeResult) -> Figure:
    """Fig. 3: the influence of every training demonstration, normal and misleading, per set."""
    influence, misleading = result.arrays.influence, result.arrays.misleading
    fig, axes = _grid(len(influence), 3, (4.2, 3.0))
    for ax, (tag, values) in zip(axes, influence.items(), strict=True):
        flags = np.asarray(misleading[tag], dtype=bool)
        index = np.arange(len(values))
        ax.scatter(index[~flags], values[~flags], s=2, color=NORMAL_COLOUR, label="normal",
                   rasterized=True)
        ax.scatter(index[flags], values[flags], s=4, color=MISLEADING_COLOUR, label="misleading",
                   rasterized=True)
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_title(set_label(tag))
        ax.set_xlabel("training demonstration")
        ax.set_ylabel("influence $I_n$")
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))
    axes[0].legend(loc="lower left", markerscale=3, fontsize=8)
    fig.suptitle(f"Influence of each training demonstration ({result.regime})")
    fig.tight_layout()
    return fig


def angle_error_figure(result: RegimeResult) -> Figure:
    """Fig. 4: |negative influence| against the angle error of each misleading demonstration."""
    arrays, sets = result.arrays, result.sets
    tags = [tag for tag in arrays.influence if sets[tag].n_misleading]
    fig, axes = _grid(len(tags), 3, (4.2, 3.0))
    for ax, tag in zip(axes, tags, strict=True):
        influence = np.asarray(arrays.influence[tag])
        chosen = np.asarray(arrays.misleading[tag], dtype=bool) & (influence < 0)
        ax.scatter(np.asarray(arrays.angle_error[tag])[chosen], -influence[chosen], s=5,
                   color=MISLEADING_COLOUR, rasterized=True)
        rho = sets[tag].angle_error_spearman
        ax.set_title(f"{set_label(tag)}: Spearman {_fmt(rho, 2)}")
        ax.set_xlabel("angle error (rad)")
        ax.set_ylabel("|negative influence|")
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))
    fig.suptitle(f"Misleading demonstrations: negative influence vs angle error "
                 f"({result.regime})")
    fig.tight_layout()
    return fig


def improvement_figure(result: RegimeResult, metric: str) -> Figure:
    """Fig. 5 (``pcr``) and 6 (``mse``): before, after (alpha 0.10) and oracle per set."""
    sets = result.sets
    tags = list(sets)
    stages = {"before": [s.before for s in sets.values()],
              "after": [s.after for s in sets.values()],
              "oracle": [s.oracle for s in sets.values()]}
    fig = Figure(figsize=(7.5, 3.6))
    ax = fig.subplots()
    width = 0.27
    for k, (stage, outcomes) in enumerate(stages.items()):
        values = [o.pcr if metric == "pcr" else o.mse for o in outcomes]
        ax.bar(np.arange(len(tags)) + (k - 1) * width, values, width, label=stage,
               color=STAGE_COLOURS[stage])
    ax.set_xticks(np.arange(len(tags)), [set_label(t) for t in tags], fontsize=8)
    ax.set_ylabel("PCR (%)" if metric == "pcr" else "MSE (rad$^2$)")
    ax.legend(fontsize=8)
    name = "PCR" if metric == "pcr" else "MSE"
    ax.set_title(f"{name} on the test set before and after improvement ({result.regime})")
    fig.tight_layout()
    return fig


def test_errors_figure(result: RegimeResult) -> Figure:
    """Fig. 7: each test demonstration's Euclidean error before against after, per set."""
    errors = result.arrays.test_errors
    fig, axes = _grid(len(errors), 3, (3.4, 3.2))
    for ax, (tag, stages) in zip(axes, errors.items(), strict=True):
        before, after = np.asarray(stages.before), np.asarray(stages.after)
        top = float(max(before.max(), after.max(), 0.5)) * 1.05
        ax.scatter(before, after, s=2, alpha=0.5, color=STAGE_COLOURS["after"], rasterized=True)
        ax.plot([0, top], [0, top], color="k", lw=0.6)
        ax.axvline(0.5, color="0.7", lw=0.6, ls="--")
        ax.axhline(0.5, color="0.7", lw=0.6, ls="--")
        ax.set_xlim(0, top)
        ax.set_ylim(0, top)
        ax.set_aspect("equal")
        lower = result.sets[tag].test_errors_lower
        ax.set_title(f"{set_label(tag)}: {100 * lower:.0f}% lower", fontsize=9)
        ax.set_xlabel("error before (rad)")
        ax.set_ylabel("error after (rad)")
    fig.suptitle(f"Per-test-demonstration error before and after ({result.regime})")
    fig.tight_layout()
    return fig


def alpha_figure(result: RegimeResult, paper_pcr: Mapping[float, float]) -> Figure:
    """Table III as a curve: test PCR of the improved Z_tr,8% against alpha, beside the paper's."""
    table = result.table_iii
    fig = Figure(figsize=(5.5, 3.4))
    ax = fig.subplots()
    ax.plot([row.alpha for row in table], [row.pcr for row in table], "-o",
            label="this benchmark")
    ax.plot(list(paper_pcr), list(paper_pcr.values()), "--s", color="0.5",
            label="the paper (its data)")
    chosen = result.alpha_selection.alpha
    ax.axvline(chosen, color="tab:orange", lw=1, label=f"chosen without test set ({chosen:.2f})")
    ax.set_xlabel(r"$\alpha$")
    ax.set_ylabel("test PCR (%)")
    ax.legend(fontsize=8)
    ax.set_title(f"{set_label(result.table_iii_set)} improved at each alpha "
                 f"({result.regime})", fontsize=10)
    fig.tight_layout()
    return fig


def baselines_figure(result: RegimeResult) -> Figure:
    """Test PCR of Algorithm 1 and the comparison strategies, per set, beside before/oracle."""
    sets = result.sets
    tags = list(sets)
    strategies = {tag: {b.method: b.outcome.pcr for b in result.baselines[tag]} for tag in tags}
    names = dict.fromkeys(name for pcrs in strategies.values() for name in pcrs)
    methods = {
        "before": [sets[t].before.pcr for t in tags],
        "algorithm 1 (alpha 0.10)": [sets[t].after.pcr for t in tags],
        **{name: [strategies[t][name] for t in tags] for name in names},
        "oracle": [sets[t].oracle.pcr for t in tags],
    }
    colours = {"before": STAGE_COLOURS["before"], "algorithm 1 (alpha 0.10)":
               STAGE_COLOURS["after"], "oracle": STAGE_COLOURS["oracle"]}
    others = iter(("tab:orange", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive"))
    fig = Figure(figsize=(10.0, 3.6))
    ax = fig.subplots()
    width = 0.8 / len(methods)
    for k, (method, values) in enumerate(methods.items()):
        ax.bar(np.arange(len(tags)) + (k - (len(methods) - 1) / 2) * width, values, width,
               label=method, color=colours.get(method) or next(others))
    ax.set_xticks(np.arange(len(tags)), [set_label(t) for t in tags], fontsize=8)
    ax.set_ylabel("test PCR (%)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title(f"Handling strategies ({result.regime})")
    fig.tight_layout()
    return fig


def fidelity_figure(result: RegimeResult) -> Figure:
    """Predicted influence against the actual leave-one-out change of the reference loss."""
    fidelity = result.fidelity
    fig = Figure(figsize=(8.0, 3.6))
    axes = fig.subplots(1, 2)
    predicted = np.asarray(fidelity.predicted)
    retrainings = (("plain", fidelity.plain), ("proximal", fidelity.proximal))
    for ax, (variant, retraining) in zip(axes, retrainings, strict=True):
        actual = np.asarray(retraining.actual)
        ax.scatter(predicted, actual, s=14)
        low = float(min(predicted.min(), actual.min()))
        high = float(max(predicted.max(), actual.max()))
        ax.plot([low, high], [low, high], color="k", lw=0.6)
        ax.set_xlabel("predicted $I_n$")
        ax.set_ylabel("actual $\\Delta L_{ref}$")
        ax.ticklabel_format(style="sci", scilimits=(-2, 2))
        ax.set_title(f"{variant} retraining: Pearson {_fmt(retraining.pearson, 3)}", fontsize=9)
    fig.suptitle(f"Influence fidelity, {set_label(result.fidelity_set)} ({result.regime})")
    fig.tight_layout()
    return fig


#: Half the side of the square shown around the performer's shoulders, in shoulder widths: an
#: arm reaches about 1.5 widths from its shoulder.
PERFORMER_VIEW = 2.2


def _performer(ax, keypoints: np.ndarray, title: str) -> None:
    """The performer's key joints in a square around the shoulders, so every panel has the
    same scale relative to the body."""
    draw_performer(ax, keypoints, ARM_JOINTS)
    left, right = keypoints[ARM_JOINTS.index("LShoulder")], keypoints[ARM_JOINTS.index("RShoulder")]
    centre = 0.5 * (left + right)
    half = PERFORMER_VIEW * float(np.linalg.norm(left - right))
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] + half, centre[1] - half)
    ax.set_title(title, fontsize=8)


def _nao(ax, angles: np.ndarray, title: str) -> None:
    draw_nao(ax, angles, "front")
    ax.set_title(title, fontsize=8)


def imitation_figure(result: RegimeResult) -> Figure:
    """Fig. 8: test poses, the performer's key joints beside the Nao posed by the teacher's
    angles, the corrupted set's policy and the improved set's policy."""
    shown = result.imitation
    label = set_label(result.imitation_set)
    count = len(shown.rows)
    fig = Figure(figsize=(10.0, 2.6 * count))
    axes = fig.subplots(count, 4, squeeze=False)
    for i in range(count):
        _performer(axes[i, 0], shown.keypoints[i], f"test demo {shown.rows[i]}")
        _nao(axes[i, 1], shown.teacher[i], "teacher's angles")
        _nao(axes[i, 2], shown.before[i],
             f"policy of {label}\nerror {shown.error_before[i]:.2f} rad")
        _nao(axes[i, 3], shown.after[i],
             f"policy of improved {label}\nerror {shown.error_after[i]:.2f} rad")
    fig.suptitle(f"Imitation of random test poses ({result.regime})")
    fig.tight_layout()
    return fig


def gallery_figure(result: RegimeResult) -> Figure:
    """The most negative training demonstrations: key joints, the Nao posed by the recorded
    action and by the policy's prediction."""
    shown = result.gallery
    count = len(shown.rows)
    columns = 2
    fig = Figure(figsize=(7.2 * columns / 2 * 1.5, 2.5 * -(-count // columns)))
    axes = fig.subplots(-(-count // columns), 3 * columns, squeeze=False).ravel()
    for ax in axes[3 * count:]:
        ax.set_visible(False)
    for i in range(count):
        ax_kp, ax_rec, ax_pred = axes[3 * i: 3 * i + 3]
        kind = "misleading" if shown.misleading[i] else "normal"
        _performer(ax_kp, shown.keypoints[i],
                   f"#{i + 1} row {shown.rows[i]} ({kind})\nI = {shown.influence[i]:.2e}")
        _nao(ax_rec, shown.recorded[i],
             f"recorded action\nangle error {shown.angle_error[i]:.2f} rad")
        _nao(ax_pred, shown.predicted[i], "policy's prediction")
    fig.suptitle(f"Most negative demonstrations of {set_label(result.gallery_set)} "
                 f"({result.regime})")
    fig.tight_layout()
    return fig


def _fmt(value: float | None, digits: int) -> str:
    return "n/a" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"



def detectors_figure(table: pd.DataFrame) -> Figure:
    """The detector study: AUROC of each detector per regime and share, and the test PCR after
    Algorithm 1 on its scores against the oracle's (line) and the corrupted set's (dashed)."""
    cases = list(dict.fromkeys(zip(table["regime"], table["share"], strict=True)))
    detectors = list(dict.fromkeys(table["detector"]))
    colours = dict(zip(detectors, ("tab:olive", "tab:orange", "tab:purple", "tab:blue",
                                   "tab:brown", "tab:pink"), strict=False))
    fig = Figure(figsize=(11.0, 3.6))
    auroc_ax, pcr_ax = fig.subplots(1, 2)
    width = 0.8 / len(detectors)
    x = np.arange(len(cases))
    rows = table.set_index(["detector", "regime", "share"])
    for k, name in enumerate(detectors):
        offset = (k - (len(detectors) - 1) / 2) * width
        auroc = [rows.loc[(name, *case), "auroc"] for case in cases]
        pcr = [rows.loc[(name, *case), "pcr_after"] for case in cases]
        auroc_ax.bar(x + offset, auroc, width, label=name, color=colours.get(name))
        pcr_ax.bar(x + offset, pcr, width, label=name, color=colours.get(name))
    first = table.drop_duplicates(["regime", "share"]).set_index(["regime", "share"])
    for i, case in enumerate(cases):
        span = (i - 0.45, i + 0.45)
        pcr_ax.plot(span, [first.loc[case, "pcr_oracle"]] * 2, color=STAGE_COLOURS["oracle"],
                    label="oracle" if i == 0 else None)
        pcr_ax.plot(span, [first.loc[case, "pcr_before"]] * 2, "--",
                    color=STAGE_COLOURS["before"], label="before" if i == 0 else None)
    labels = [f"{regime}\n{100 * share:g} %" for regime, share in cases]
    for ax, title in ((auroc_ax, "AUROC (misleading vs correct)"),
                      (pcr_ax, "test PCR after Algorithm 1 (%)")):
        ax.set_xticks(x, labels, fontsize=8)
        ax.set_title(title, fontsize=10)
    auroc_ax.set_ylim(0.5, 1.0)
    pcr_ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    return fig


def error_kinds_figure(table: pd.DataFrame) -> Figure:
    """The error-kind study, one row of panels per regime: each detector's AUROC, and the share
    of the test-PCR gap to the oracle its removal recovered, per error kind (or mixture) and
    misleading share. ``auto`` is one series whichever candidate it chose; with several
    policies each series is named by its policy too."""
    series = np.where(table["auto"], "auto", table["detector"])
    if table["policy"].nunique() > 1:
        series = table["policy"] + ": " + series
    table = table.assign(series=series)
    regimes = list(dict.fromkeys(table["regime"]))
    detectors = list(dict.fromkeys(table["series"]))
    colours = dict(zip(detectors, ("tab:olive", "tab:orange", "tab:purple", "tab:blue",
                                   "tab:brown", "tab:pink"), strict=False))
    cases = {regime: list(dict.fromkeys(zip(group["errors"], group["share"], strict=True)))
             for regime, group in table.groupby("regime", sort=False)}
    most = max(len(c) for c in cases.values())
    panel = max(4.5, 0.22 * most * len(detectors) + 1.5)
    fig = Figure(figsize=(2 * panel + 1.5, 3.4 * len(regimes)))
    axes = fig.subplots(len(regimes), 2, squeeze=False)
    width = 0.8 / len(detectors)
    values = {(row.series, row.regime, row.errors, row.share): row
              for row in table.itertuples(index=False)}
    for (auroc_ax, gap_ax), regime in zip(axes, regimes, strict=True):
        x = np.arange(len(cases[regime]))
        for k, name in enumerate(detectors):
            offset = (k - (len(detectors) - 1) / 2) * width
            rows = [values.get((name, regime, *case)) for case in cases[regime]]
            for ax, column in ((auroc_ax, "auroc"), (gap_ax, "gap_recovered")):
                heights = [np.nan if row is None else _number(getattr(row, column))
                           for row in rows]
                ax.bar(x + offset, heights, width, label=name, color=colours.get(name))
        auroc_ax.axhline(0.5, color="0.6", lw=0.6, ls="--")
        auroc_ax.set_ylim(0.0, 1.0)
        gap_ax.axhline(1.0, color=STAGE_COLOURS["oracle"], lw=0.8, label="oracle")
        gap_ax.axhline(0.0, color=STAGE_COLOURS["before"], lw=0.8, ls="--", label="before")
        labels = [_case_label(errors, share) for errors, share in cases[regime]]
        for ax, title in ((auroc_ax, "AUROC (misleading vs correct)"),
                          (gap_ax, "share of the PCR gap recovered")):
            ax.set_xticks(x, labels, fontsize=7)
            ax.set_title(f"{regime}: {title}", fontsize=10)
    axes[0, 1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    return fig


def _case_label(errors: str, share: float) -> str:
    """``"glitch+mirror", 0.08`` -> three lines: ``glitch+``, ``mirror``, ``8 %``."""
    return errors.replace("+", "+\n") + f"\n{100 * share:g} %"


def _number(value) -> float:
    """A table cell as a float for a bar; undefined (None) as NaN, which draws no bar."""
    return np.nan if value is None else float(value)
