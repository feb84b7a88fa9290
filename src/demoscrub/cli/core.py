"""Core commands: train, influence, clean, evaluate."""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

import click
import numpy as np
import pandas as pd

from demoscrub.atomic import all_or_nothing
from demoscrub.cli.options import Finite, comma_list
from demoscrub.cli.paths import Command, Input, Output
from demoscrub.cli.sources import dataset_options, key_options, load_set, load_sets
from demoscrub.data.checks import check_trainable, implausible_warning, undetected_warning
from demoscrub.data.demoset import DemoSet
from demoscrub.errors import DemoscrubError
from demoscrub.influence import distributed
from demoscrub.influence.curvature import CURVATURES
from demoscrub.influence.scores import ALL_SOLVERS
from demoscrub.metrics import DEFAULT_PCR_THRESHOLD, action_mse, euclidean_errors, pcr
from demoscrub.policies.estimators import (
    CLASS_PREFIX,
    ESTIMATOR_POLICIES,
    EstimatorReport,
    is_estimator_policy,
)
from demoscrub.policies.io import (
    ESTIMATOR_SUFFIX,
    TORCH_SUFFIX,
    TrainedPolicy,
    load_policy,
    save_policy,
)
from demoscrub.policies.limiting_filter import read_limiting_filter
from demoscrub.serial import jsonable


def columns_options(f):
    f = click.option(
        "--action-cols",
        metavar="GLOBS",
        help="Comma-separated glob patterns of action columns (default 'action.*').",
    )(f)
    f = click.option(
        "--state-cols",
        metavar="GLOBS",
        help="Comma-separated glob patterns of state columns (default 'state.*').",
    )(f)
    return f


def policy_options(f):
    f = click.option(
        "--policy-params",
        metavar="JSON",
        default=None,
        help="Constructor parameters of an estimator policy as a JSON object, over its defaults, "
        "e.g. '{\"n_neighbors\": 1, \"weights\": \"distance\"}' for knn (docs/policies.md).",
    )(f)
    f = click.option(
        "--max-iter",
        default=1000,
        show_default=True,
        help="Most L-BFGS iterations when deriving a network policy.",
    )(f)
    f = click.option(
        "--limits",
        "limits_path",
        type=Input(dir_okay=False),
        help="Limiting filter: JSON {name: [low, high]} or CSV name,low,high.",
    )(f)
    f = click.option(
        "--l2",
        type=Finite(min=0),
        default=None,
        help="Ridge penalty (l2/2)||theta||^2 of policy derivation "
        "(default 0 for linear, 1e-4 for networks).",
    )(f)
    f = click.option(
        "--policy",
        "policy_spec",
        type=Input(),
        default="mlp",
        show_default=True,
        help="Policy to derive: linear, mlp, convnet (or a domain policy); one without gradients: "
        "knn, forest, gbr, gp or sklearn:package.module.Class (--policy-params); or a saved "
        "policy (.pt, .joblib) to use as theta_hat without retraining.",
    )(f)
    return f


def common_options(f):
    f = click.option("--quiet", "-q", is_flag=True, help="No progress bars.")(f)
    f = click.option(
        "--json", "as_json", is_flag=True, help="Print a machine-readable summary on stdout."
    )(f)
    f = click.option(
        "--seed",
        default=0,
        show_default=True,
        help="Seed of every random choice (initial weights, power iteration).",
    )(f)
    return f


def influence_options(f):
    f = click.option(
        "--batch-size",
        default=8192,
        show_default=True,
        help="Demonstrations per batch in curvature products and the JVP.",
    )(f)
    f = click.option(
        "--damping",
        type=Finite(min=0, min_open=True),
        default=None,
        help="Damping lambda of (H + lambda I); default 1e-3 x the largest eigenvalue.",
    )(f)
    f = click.option(
        "--solver",
        type=click.Choice(("auto", *ALL_SOLVERS)),
        default="auto",
        show_default=True,
        help="Inverse-curvature solver; auto = direct up to 500 parameters, else cg; ekfac = "
        "eigenvalue-corrected Kronecker factors of the Linear layers (approximate, fastest).",
    )(f)
    f = click.option(
        "--curvature",
        type=click.Choice(CURVATURES),
        default="hessian",
        show_default=True,
        help="H of eq. 10: the exact Hessian or the Gauss-Newton matrix.",
    )(f)
    f = click.option(
        "--refits",
        type=click.IntRange(min=2),
        default=None,
        help="--detector loo: the most re-fits; exact effects when the episodes need no more "
        "(default 200).",
    )(f)
    f = click.option(
        "--neighbours",
        type=click.IntRange(min=1),
        default=None,
        help="--detector knn-shapley: K of the k-NN policy whose Shapley values are computed "
        "(default 5).",
    )(f)
    f = click.option(
        "--candidates",
        metavar="LIST",
        default=None,
        callback=lambda ctx, param, value: None if value is None else tuple(comma_list(value)),
        help="--detector auto: the detectors it chooses among, comma-separated (default its "
        "own list, docs/detectors.md): add cv-forest, or give kinematic alone to remove only "
        "rows whose angles contradict their key joints.",
    )(f)
    f = click.option(
        "--outlier-rule",
        type=click.Choice(("teacher", "gaussian")),  # select.OUTLIER_RULES (imported late)
        default=None,
        help="--detector auto: the residual candidates' loss tolerance; teacher (default) "
        "widens the chi-square rule to the tail of the teacher's own held-out losses, so that "
        "rows fitted as well as the teacher's are kept; gaussian takes the chi-square rule "
        "alone, and removes hard rows too where that helps the policy. --detector kinematic: "
        "its tolerance likewise, by the teacher's own misfits (auto's kinematic candidates "
        "keep the chi-square rule: docs/detectors.md).",
    )(f)
    f = click.option(
        "--criterion",
        type=click.Choice(("log", "squared")),  # select.CRITERIA (imported late)
        default=None,
        help="--detector auto: how each proposal's re-fit is judged on the held-out reference "
        "rows; log (default): the mean of log(1 + L / c), L a row's mean squared action error "
        "and c the policy's median L there, so that a few rows it gets far wrong anyway do not "
        "decide; squared: the mean of L (docs/detectors.md).",
    )(f)
    f = click.option(
        "--put-back",
        type=click.FloatRange(0, 1, max_open=True),
        default=None,
        help="--detector auto: after each choice, the chosen rows go back that the policy "
        "re-fitted without them predicts as well as this quantile of the teacher's held-out "
        "rows (0: none go back; docs/detectors.md).",
    )(f)
    f = click.option(
        "--gain-bound",
        type=click.FloatRange(min=0),
        default=None,
        help="--detector auto: the standard errors by which a first round's removal must beat "
        "removing nothing on the held-out reference rows, or nothing is removed (default 2; "
        "docs/detectors.md).",
    )(f)
    f = click.option(
        "--view-losses",
        type=click.Choice(("moment", "row")),  # select.VIEW_LOSSES (imported late)
        default=None,
        help="--detector auto, with camera views of a moment (an episode and a frame column): "
        "what its loss candidates judge; moment (default): the median loss of the moment's "
        "views, the action they share, so that a view the policy cannot read is kept; row: "
        "each view's own loss (docs/detectors.md).",
    )(f)
    f = click.option(
        "--view-misfits",
        type=click.Choice(("moment", "row")),  # select.VIEW_LOSSES (imported late)
        default=None,
        help="--detector auto, with camera views of a moment: what its kinematic candidates "
        "judge; moment: the median misfit of the moment's views to the action they share; "
        "row (default): each view's own (docs/detectors.md).",
    )(f)
    f = click.option(
        "--acquit/--no-acquit",
        default=None,
        help="--detector auto, with camera views on the Nao layout: whether the loss candidates "
        "keep the moments whose recorded angles fit the key joints their views saw (default: "
        "acquit; docs/detectors.md).",
    )(f)
    f = click.option(
        "--placebos",
        type=click.IntRange(min=0),
        default=None,
        help="--detector auto: re-fits without random rows beside the first round's proposals; "
        "how far chance moves their held-out loss counts in every comparison of the choice "
        "(default 0: none; 8 was measured, docs/detectors.md).",
    )(f)
    f = click.option(
        "--rounds",
        type=click.IntRange(min=1),
        default=None,
        help="--detector auto: the most rounds of choosing again on what a choice keeps, the "
        "policy re-fitted without the removed rows, while a round earns its removal "
        "(default 3; 1 chooses once). --detector refit-residual: its rounds of trimming and "
        "re-fitting (default 1).",
    )(f)
    return f


#: Command-line options that become fields of the detector's options dataclass (by field name).
DETECTOR_OPTIONS = {
    "curvature": "curvature",
    "solver": "solver",
    "damping": "damping",
    "batch_size": "batch_size",
    "device": "device",
    "neighbours": "k",
    "refits": "refits",
    "candidates": "candidates",
    "outlier_rule": "outlier_rule",
    "criterion": "criterion",
    "put_back": "put_back",
    "gain_bound": "gain_bound",
    "view_losses": "view_losses",
    "view_misfits": "view_misfits",
    "acquit": "acquit",
    "placebos": "placebos",
    "rounds": "rounds",
}


def detector_options(detector: str) -> dict:
    """The detector options given on the command line, validated by the detector's options
    dataclass (which refuses one it does not have) before any work."""
    from demoscrub.detectors import get_detector

    ctx = click.get_current_context()
    given = {
        field: ctx.params[name]
        for name, field in DETECTOR_OPTIONS.items()
        if name in ctx.params
        and ctx.get_parameter_source(name) == click.core.ParameterSource.COMMANDLINE
    }
    known = {f.name for f in fields(get_detector(detector).options)}
    for name, field in DETECTOR_OPTIONS.items():
        if name != field and field in given and field not in known:
            raise DemoscrubError(
                f"--{name.replace('_', '-')} does not apply to --detector {detector}"
            )
    get_detector(detector).make_options(given)
    return given


def _check_values(*sets: DemoSet) -> None:
    """Refuse values too large to compute with; warn (one line per set and kind) of implausible
    values and of key joints at (0, 0)."""
    for demos in sets:
        check_trainable(demos)
    for demos in sets:
        for warning in (implausible_warning(demos), undetected_warning(demos)):
            if warning:
                click.echo(f"demoscrub: warning: {warning}", err=True)


def _policy_params(text: str | None) -> dict:
    """``--policy-params``: a JSON object, refused in one line otherwise."""
    if text is None:
        return {}
    try:
        params = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DemoscrubError(f"--policy-params: not JSON ({exc})") from exc
    if not isinstance(params, dict):
        raise DemoscrubError(
            f"--policy-params: expected a JSON object {{\"name\": value}}, got {text}"
        )
    return params


def _given(name: str) -> bool:
    ctx = click.get_current_context()
    return ctx.get_parameter_source(name) == click.core.ParameterSource.COMMANDLINE


def _policy(
    spec: str, train: DemoSet, l2, seed, limits_path, max_iter, quiet, params=None,
    detector: str | None = None,
):
    """A saved policy file, or a policy derived from ``train`` by name (an estimator policy
    with ``--policy-params``), to its exact minimum unless ``detector`` needs none."""
    from demoscrub.detectors import get_detector
    from demoscrub.policies.fit import derivation_for, fit_policy

    limiting = read_limiting_filter(limits_path) if limits_path else None
    estimator = is_estimator_policy(spec)
    if params is not None and not estimator:
        raise DemoscrubError(
            f"--policy-params applies to the estimator policies ({', '.join(ESTIMATOR_POLICIES)}, "
            f"{CLASS_PREFIX}package.module.Class), not to --policy {spec}"
        )
    if estimator:
        for option in ("l2", "max_iter"):
            if _given(option):
                raise DemoscrubError(
                    f"--{option.replace('_', '-')} does not apply to --policy {spec}: it has no "
                    "parameters to derive"
                )
        return fit_policy(
            train, spec, seed=seed, limiting_filter=limiting, **_policy_params(params)
        )
    if spec.endswith((TORCH_SUFFIX, ESTIMATOR_SUFFIX)):
        policy = load_policy(spec)
        if list(policy.state_names) != list(train.state_names) or list(
            policy.action_names
        ) != list(train.action_names):
            raise DemoscrubError(
                f"{spec}: the policy was derived on other columns than {train.source} holds "
                f"(its states {policy.state_names[:4]}..., actions "
                f"{policy.action_names[:4]}...); columns are matched by name"
            )
        if limiting is not None:
            policy.limiting_filter = limiting.aligned(policy.action_names)
        return policy, None
    exact = detector is None or get_detector(detector).needs_gradient
    return fit_policy(
        train, spec, l2=l2, seed=seed, limiting_filter=limiting, max_iter=max_iter, quiet=quiet,
        **derivation_for(exact),
    )


def _emit(summary: dict, as_json: bool, lines: list[str]) -> None:
    if as_json:
        click.echo(json.dumps(jsonable(summary, digits=None), indent=2))
    else:
        for line in lines:
            click.echo(line)


def _write_frame(frame: pd.DataFrame, path) -> None:
    frame.to_csv(path, index=False)


def _derivation_line(report, detector: str | None = None) -> str:
    from demoscrub.detectors import get_detector

    if report is None:
        return "policy: loaded (not retrained)"
    if isinstance(report, EstimatorReport):
        return f"policy fitted: training loss {report.train_loss:.6g} in {report.seconds:.2f} s"
    if report.converged:
        state = "converged"
    elif detector is None or get_detector(detector).needs_gradient:
        state = "NOT converged (influence assumes a minimum)"
    else:
        state = f"a fit, not the exact minimum, which --detector {detector} does not need"
    return (
        f"policy derived: training loss {report.train_loss:.6g}, gradient norm "
        f"{report.grad_norm:.2e} after {report.iterations} iterations ({state})"
    )


def selection_options(f):
    """Options choosing one set from an episodic data set (``train``, ``evaluate``)."""
    f = click.option(
        "--episodes", metavar="LIST", help="Episodes to use (comma-separated indices or names)."
    )(f)
    f = click.option("--mask", metavar="KEY", help="robomimic filter key selecting the demos.")(f)
    return key_options(f)


@click.command(cls=Command)
@click.argument("train_path", metavar="TRAIN", type=Input())
@click.option(
    "--out",
    required=True,
    type=Output(suffixes=(TORCH_SUFFIX, ESTIMATOR_SUFFIX)),
    help="Where to save the policy: .pt for a network, .joblib for an estimator policy.",
)
@columns_options
@selection_options
@policy_options
@common_options
def train(
    train_path,
    out,
    state_cols,
    action_cols,
    obs_keys,
    action_key,
    mask,
    episodes,
    policy_spec,
    l2,
    limits_path,
    max_iter,
    policy_params,
    seed,
    as_json,
    quiet,
):
    """Derive a policy from TRAIN (eq. 1-2) and save it.

    TRAIN is a CSV/Parquet/NPZ table, a robomimic HDF5 file, a LeRobot folder or a Minari data
    set."""
    suffix = ESTIMATOR_SUFFIX if is_estimator_policy(policy_spec) else TORCH_SUFFIX
    saved = policy_spec.endswith((TORCH_SUFFIX, ESTIMATOR_SUFFIX))
    if not saved and Path(out).suffix.lower() != suffix:
        raise DemoscrubError(f"--out {out}: a {policy_spec} policy is saved as a {suffix} file")
    data = load_set(
        train_path, state_cols=state_cols, action_cols=action_cols, obs_keys=obs_keys,
        action_key=action_key, mask=mask, episodes=episodes,
    )
    _check_values(data)
    policy, report = _policy(
        policy_spec, data, l2, seed, limits_path, max_iter, quiet, policy_params
    )
    with all_or_nothing() as staging:
        save_policy(policy, staging.file(out))
    summary = {"policy": out, "derivation": None if report is None else report.to_dict()}
    _emit(summary, as_json, [_derivation_line(report), f"saved {out}"])


def detector_option(f):
    from demoscrub.detectors import DEFAULT_DETECTOR, DETECTORS

    return click.option(
        "--detector",
        type=click.Choice(sorted(DETECTORS)),
        default=DEFAULT_DETECTOR,
        show_default=True,
        help="Per-demonstration score: 'paper' is the seed paper's influence on the mean "
        "reference loss (eq. 11); see docs/detectors.md for the others.",
    )(f)


@click.command(cls=Command)
@click.argument("train_path", metavar="TRAIN", type=Input())
@click.argument("ref_path", metavar="[REF]", type=Input(), required=False)
@click.option(
    "--out",
    required=True,
    type=Output(suffixes=(".csv",)),
    help="CSV of scores: row, id, episode, score (the detector's signed score; the "
    "influence itself with --detector paper), negative.",
)
@click.option(
    "--episodes-csv",
    type=Output(suffixes=(".csv",)),
    help="Also write per-episode influences (sum over steps) to this CSV.",
)
@click.option(
    "--device",
    default="cpu",
    show_default=True,
    help="Where the influence computation of --detector paper runs: cpu, cuda or cuda:N. Under "
    "torchrun (torchrun --nproc-per-node P -m demoscrub influence --detector paper ...) each "
    "process scores a shard of TRAIN, with gloo on CPU and NCCL on CUDA; rank 0 writes the "
    "outputs.",
)
@detector_option
@columns_options
@dataset_options
@policy_options
@influence_options
@common_options
def influence(
    train_path,
    ref_path,
    out,
    episodes_csv,
    device,
    detector,
    state_cols,
    action_cols,
    obs_keys,
    action_key,
    train_mask,
    ref_mask,
    train_episodes,
    ref_episodes,
    policy_spec,
    l2,
    limits_path,
    max_iter,
    policy_params,
    curvature,
    solver,
    damping,
    batch_size,
    neighbours,
    refits,
    candidates,
    outlier_rule,
    criterion,
    put_back,
    gain_bound,
    view_losses,
    view_misfits,
    acquit,
    placebos,
    rounds,
    seed,
    as_json,
    quiet,
):
    """Score every demonstration of TRAIN against the reference set REF (--detector; with
    --detector paper: its influence on the loss over REF, eq. 11).

    Positive = helpful; negative = bad (with paper: removing it would lower the reference loss).
    TRAIN and REF are CSV/Parquet/NPZ tables, or a robomimic HDF5 file, LeRobot folder or Minari
    data set (REF may then be omitted and chosen with --ref-mask or --ref-episodes).
    """
    from demoscrub.detectors import detect

    options = detector_options(detector)
    if detector != "paper" and distributed.launched_by_torchrun():
        raise DemoscrubError(
            f"--detector {detector} runs in one process on the CPU; --device and torchrun "
            "apply to the paper detector"
        )
    if distributed.launched_by_torchrun():
        distributed.init_from_environment(device)
        click.get_current_context().call_on_close(distributed.leave)
    rank = distributed.world()[0]
    quiet = quiet or rank != 0
    sets = load_sets(
        train_path,
        ref_path,
        state_cols=state_cols,
        action_cols=action_cols,
        obs_keys=obs_keys,
        action_key=action_key,
        train_mask=train_mask,
        ref_mask=ref_mask,
        train_episodes=train_episodes,
        ref_episodes=ref_episodes,
    )
    data, reference = sets.train, sets.reference
    if episodes_csv and data.episodes is None:
        raise DemoscrubError(f"{data.source}: --episodes-csv needs an 'episode' column")
    if rank == 0:
        _check_values(data, reference)
    policy, report = _policy(
        policy_spec, data, l2, seed, limits_path, max_iter, quiet,
        policy_params, detector,
    )
    result = detect(detector, policy, data, reference, seed=seed, quiet=quiet, **options)
    if rank != 0:
        return
    with all_or_nothing() as staging:
        _write_frame(score_frame(data, result.score, result.reasons), staging.file(out))
        if episodes_csv:
            _write_episode_table(
                data, result.score, np.zeros(len(data), bool), staging.file(episodes_csv)
            )
    negative = int(result.negative.sum())
    summary = {
        "out": out,
        "n_train": len(data),
        "n_negative": negative,
        "detector": detector,
        "derivation": None if report is None else report.to_dict(),
        "diagnostics": result.diagnostics,
    }
    _emit(
        summary,
        as_json,
        [
            _derivation_line(report, detector),
            f"{detector} scores of {len(data)} demonstrations against {len(reference)} reference "
            f"demonstrations: {negative} negative",
            *_choice_lines(result.diagnostics),
            _diagnostics_line(result.diagnostics),
            f"wrote {out}" + (f" and {episodes_csv}" if episodes_csv else ""),
        ],
    )
    _warn(result.diagnostics)


def _warn(diagnostics: dict) -> None:
    """The computation's warnings, one line each on stderr (also in --json's diagnostics)."""
    for warning in diagnostics.get("warnings", []):
        click.echo(f"demoscrub: warning: {warning}", err=True)


def _diagnostics_line(d: dict) -> str:
    if "solver" not in d:
        return f"{d.get('seconds', {}).get('total', 0.0):.2f} s"
    return (
        f"curvature {d['curvature']}, solver {d['solver']} "
        f"(residual {d['solver_residual']:.1e}), damping {d['damping']:.3g}, "
        f"{d['seconds']['total']:.2f} s"
    )


def _write_episode_table(data: DemoSet, scores: np.ndarray, removed: np.ndarray, path: str) -> None:
    from demoscrub.data.episodic import episode_table

    if data.episodes is None:
        raise DemoscrubError(f"{data.source}: per-episode output needs an 'episode' column")
    _write_frame(episode_table(data.episodes, scores, removed), path)


def score_frame(data: DemoSet, scores: np.ndarray,
                reasons: np.ndarray | None = None) -> pd.DataFrame:
    """One line per training demonstration: row, id, episode, score, negative, and with
    ``auto``'s ``reasons`` why its choice removes the row (empty where it keeps it)."""
    columns: dict[str, np.ndarray] = {"row": np.arange(len(data))}
    if data.ids is not None:
        columns["id"] = data.ids
    if data.episodes is not None:
        columns["episode"] = data.episodes
    columns["score"] = scores
    columns["negative"] = scores < 0
    if reasons is not None:
        columns["why"] = reasons
    return pd.DataFrame(columns)


@click.command(cls=Command)
@click.argument("train_path", metavar="TRAIN", type=Input())
@click.argument("ref_path", metavar="[REF]", type=Input(), required=False)
@click.option(
    "--out",
    type=Output(),
    help="Tables: the improved training set (format from the suffix). robomimic: the "
    "copy with the new filter key. LeRobot: the episodes-to-delete file for "
    "lerobot-edit-dataset. Minari: kept episode ids (JSON). Inputs are never "
    "modified.",
)
@click.option(
    "--removed",
    "removed_path",
    type=Output(suffixes=(".csv",)),
    help="Removal log CSV: order, row, id, score (and episode, episode_score by episode).",
)
@click.option(
    "--alpha",
    default=None,
    type=Finite(0, 1),
    help="Threshold of the negative proportion r of the scores (Algorithm 1, eq. 12). Default: "
    "with --detector auto the alpha chosen on the held-out part of the reference set, else "
    "0.10 (the paper's).",
)
@click.option(
    "--strategy",
    type=click.Choice(("algorithm1", "remove-all-negative", "top-k")),
    default="algorithm1",
    show_default=True,
    help="algorithm1 (the paper), or a comparison strategy.",
)
@click.option("--k", type=int, default=None, help="How many to remove with --strategy top-k.")
@click.option(
    "--group-by",
    type=click.Choice(("episode", "none")),
    default=None,
    help="Score and remove whole episodes (influences summed per episode). Default: "
    "episodes for robomimic/LeRobot/Minari, single demonstrations for tables.",
)
@click.option(
    "--aggregate",
    type=click.Choice(("sum", "mean")),
    default="sum",
    show_default=True,
    help="An episode's score from its demonstrations' (sum: the first-order effect of "
    "removing the whole episode).",
)
@click.option(
    "--episodes-csv",
    type=Output(suffixes=(".csv",)),
    help="Per-episode influence, decision and rank as CSV.",
)
@click.option(
    "--figure",
    "figure_path",
    type=Output(suffixes=(".png", ".pdf", ".svg")),
    help="Bar chart of per-episode influence (removed ones highlighted): PNG, PDF or SVG.",
)
@click.option(
    "--mask-name",
    default="demoscrub_kept",
    show_default=True,
    help="robomimic: name of the new filter key listing the kept demos.",
)
@click.option(
    "--in-place",
    is_flag=True,
    help="robomimic: add the filter key to TRAIN itself (atomically) instead of a copy.",
)
@click.option(
    "--out-dataset",
    type=Output(folder=True),
    help="LeRobot: also write a new data set folder without the removed episodes.",
)
@click.option(
    "--decisions",
    "decisions_path",
    type=Input(dir_okay=False, exists=True),
    help="A teacher's verdicts from demoscrub review: kept ones are never removed, removed "
    "ones always are, Algorithm 1 decides the rest.",
)
@detector_option
@columns_options
@dataset_options
@policy_options
@influence_options
@common_options
def clean(
    train_path,
    ref_path,
    out,
    removed_path,
    alpha,
    strategy,
    k,
    group_by,
    aggregate,
    episodes_csv,
    figure_path,
    mask_name,
    in_place,
    out_dataset,
    decisions_path,
    detector,
    state_cols,
    action_cols,
    obs_keys,
    action_key,
    train_mask,
    ref_mask,
    train_episodes,
    ref_episodes,
    policy_spec,
    l2,
    limits_path,
    max_iter,
    policy_params,
    curvature,
    solver,
    damping,
    batch_size,
    neighbours,
    refits,
    candidates,
    outlier_rule,
    criterion,
    put_back,
    gain_bound,
    view_losses,
    view_misfits,
    acquit,
    placebos,
    rounds,
    seed,
    as_json,
    quiet,
):
    """Remove the bad demonstrations of TRAIN, judged on the reference set REF; write the rest."""
    from demoscrub.data.decisions import load as load_decisions
    from demoscrub.pipeline import clean as run_clean

    options = detector_options(detector)
    if decisions_path and strategy != "algorithm1":
        raise DemoscrubError(f"--decisions applies to --strategy algorithm1, not {strategy}")
    decisions = load_decisions(decisions_path) if decisions_path else None
    if strategy == "top-k" and k is None:
        raise DemoscrubError("--strategy top-k needs --k")
    if out is None and not in_place and out_dataset is None:
        raise DemoscrubError(
            "--out is required (or --in-place for robomimic, --out-dataset for LeRobot)"
        )
    from demoscrub.data.episodic import check_out_suffix, detect_format

    fmt = detect_format(train_path)
    check_out_suffix(fmt, out)
    if in_place and fmt != "robomimic":
        raise DemoscrubError("--in-place applies to robomimic files only")
    if fmt == "table" and out is None:
        raise DemoscrubError("--out is required for tables: where to write the improved set")
    if out_dataset is not None and fmt != "lerobot":
        raise DemoscrubError("--out-dataset applies to LeRobot data sets only")
    sets = load_sets(
        train_path,
        ref_path,
        state_cols=state_cols,
        action_cols=action_cols,
        obs_keys=obs_keys,
        action_key=action_key,
        train_mask=train_mask,
        ref_mask=ref_mask,
        train_episodes=train_episodes,
        ref_episodes=ref_episodes,
    )
    data, reference = sets.train, sets.reference
    if (episodes_csv or figure_path) and data.episodes is None:
        raise DemoscrubError(f"{data.source}: per-episode output needs an 'episode' column")
    group_by = {None: "default", "none": None}.get(group_by, group_by)
    if group_by == "episode" and data.episodes is None:
        raise DemoscrubError(f"{data.source}: --group-by episode needs an 'episode' column")
    _check_values(data, reference)
    policy, _ = _policy(
        policy_spec, data, l2, seed, limits_path, max_iter, quiet,
        policy_params, detector,
    )
    outcome = run_clean(
        data,
        reference,
        policy,
        detector=detector,
        strategy=strategy,
        alpha=alpha,
        k=k,
        group_by=group_by,
        aggregate=aggregate,
        seed=seed,
        quiet=quiet,
        detector_options=options,
        decisions=decisions,
    )
    from demoscrub.data.episodic import episode_table, plot_episode_influence, write_decision

    with all_or_nothing() as staging:
        if removed_path:
            _write_frame(removal_log(data, outcome, decisions), staging.file(removed_path))
        if episodes_csv or figure_path:
            table = episode_table(data.episodes, outcome.scores.score, ~outcome.kept_rows)
            if episodes_csv:
                _write_frame(table, staging.file(episodes_csv))
            if figure_path:
                plot_episode_influence(table, staging.file(figure_path))
        # Last: with --in-place it replaces TRAIN, once everything else has been written.
        written = write_decision(
            train_path,
            data,
            outcome.kept_rows,
            staging,
            out,
            in_place=in_place,
            mask_name=mask_name,
            out_dataset=out_dataset,
        )
    written += [p for p in (removed_path, episodes_csv, figure_path) if p]
    h = outcome.handling
    unit = "episodes" if outcome.group_labels is not None else "demonstrations"
    n_removed_rows = int((~outcome.kept_rows).sum())
    summary = {
        "written": written,
        "strategy": strategy,
        "alpha": outcome.alpha,
        "detector": detector,
        "r_before": h.r_before,
        "r_after": h.r_after,
        f"n_removed_{unit}": len(h.removed),
        "n_removed_rows": n_removed_rows,
        "n_kept_rows": int(outcome.kept_rows.sum()),
        "diagnostics": outcome.scores.diagnostics,
    }
    verdict_lines = []
    if decisions is not None:
        alone, verdicts = outcome.without_verdicts, decisions.verdicts()
        summary["verdicts"] = {
            "file": decisions_path,
            "kept": sum(v == "keep" for v in verdicts.values()),
            "removed": sum(v == "remove" for v in verdicts.values()),
            "without_verdicts": {"r_after": alone.r_after, f"n_removed_{unit}": len(alone.removed)},
        }
        verdict_lines = [
            f"teacher's verdicts ({decisions_path}): {summary['verdicts']['kept']} kept, "
            f"{summary['verdicts']['removed']} removed; without them Algorithm 1 would remove "
            f"{len(alone.removed)} {unit} (r after {alone.r_after:.4f})",
        ]
    _emit(
        summary,
        as_json,
        [
            *_choice_lines(outcome.scores.diagnostics),
            f"{outcome.scores.diagnostics.get('scored_by', detector)} scores: negative proportion "
            f"r = {h.r_before:.4f} before, {h.r_after:.4f} after (alpha = {outcome.alpha:g})"
            + (" with the teacher's verdicts" if decisions is not None else "")
            + (", the rows of earlier rounds put first"
               if _removing_rounds(outcome.scores.diagnostics) > 1 else ""),
            f"removed {len(h.removed)} of {h.n_total} {unit} ({n_removed_rows} rows); "
            f"kept {int(outcome.kept_rows.sum())}",
            *verdict_lines,
            *(f"wrote {w}" for w in written),
        ],
    )
    _warn(outcome.scores.diagnostics)


def _choice_lines(d: dict) -> list[str]:
    """What --detector auto chose and the held-out reference numbers behind the choice."""
    if "candidates" not in d:
        return []  # nothing was chosen: the fallback's warning says why
    best = min((c for c in d["candidates"] if not c.get("stopped_early")),
               key=lambda c: c["validation_loss"])
    none = next(c for c in d["candidates"] if c["detector"] == "none")
    contradicted = d.get("n_contradicted", 0)
    beyond = f" beyond the {contradicted} contradicted rows" if contradicted else ""
    first = d["choice_rounds"][0]
    chose = (
        f"to remove nothing{beyond} (rows ranked by {d['scored_by']})" if first["chosen"] == "none"
        else f"{first['chosen']} at alpha {first['alpha']:g} ({first['n_removed']} rows)"
    )
    lines = [
        f"auto: chose {chose} on {d['n_validation']} held-out reference demonstrations, "
        f"{d['refits']} re-fits in {d['seconds']['total']:.1f} s",
    ]
    if d.get("refits_stopped_early"):
        lines.append(f"  {d['refits_stopped_early']} re-fits stopped after {d['race_iter']} "
                     f"iterations, more than {d['race_bound']:g} standard errors behind the "
                     f"best proposal's validation loss then")
    if contradicted:
        lines.append(f"  {contradicted} rows record an action the other camera views of their "
                     f"moment contradict (elsewhere the views agree exactly): every proposal "
                     f"removes them first")
    measure = ("validation loss" if d.get("criterion", "squared") == "squared" else
               f"validation loss, mean log(1 + L / {d['criterion_knee']:.3g})")
    bound = d.get("gain_bound")
    lottery = d.get("lottery_sd", 0.0)
    unit = "standard error" + (" (the re-fits' lottery included)" if lottery > 0 else "")
    rule = f"the fewest removals within one {unit} of the best were chosen" + (
        "" if bound is None else
        f", among those beating removing nothing by {bound:g} standard errors")
    if d.get("placebo_refits"):
        gains = d["placebo_gains"]
        lines.append(
            f"  {d['placebo_refits']} re-fits without {min(d['placebo_sizes'])}-"
            f"{max(d['placebo_sizes'])} random rows changed the validation loss by "
            f"{min(gains):+.3g} to {max(gains):+.3g}: the re-fits' lottery, sd {lottery:.3g} "
            f"beyond the validation rows' sampling error, counts in every comparison")
    if d.get("view_losses") == "moment":
        lines.append("  the loss candidates judged each moment's median loss over its camera "
                     "views (the action they share): a view the policy cannot read is kept")
    if d.get("n_acquitted"):
        lines.append(f"  {d['n_acquitted']} rows whose moment's angles fit the key joints its "
                     "views saw were acquitted by the loss candidates (--no-acquit: judged "
                     "by their losses alone)")
    if d.get("view_misfits") == "moment":
        lines.append("  the kinematic candidates judged each moment's median misfit over its "
                     "camera views to the action they share")
    lines += [
        f"  {measure}: removing nothing{beyond} {none['validation_loss']:.6g}, best "
        f"{best['validation_loss']:.6g} ({best['detector']} at alpha {best['alpha']:g}, "
        f"{best['n_removed']} rows); {rule}",
        *_round_lines(d),
    ]
    if d.get("n_put_back"):
        lines.append(f"  {d['n_put_back']} of the chosen rows were put back: the policy "
                     f"re-fitted without them predicts them within the {d['put_back']:.0%} "
                     f"quantile of its losses on the teacher's held-out rows (--put-back)")
    if d.get("rough_kept_rows"):
        lines.append(f"  kept {d['rough_kept_rows']} rows of {d['rough_kept_episodes']} episodes "
                     f"as rough from frame to frame as a careless operator's: removing them did "
                     f"not earn its place on the held-out reference (--detector jitter removes "
                     f"them)")
    if d.get("lag_shift", 0.0) > 0:
        lines.append(f"  the teacher's own frames score as lagged more often than the normal rule "
                     f"allows: temporal's zero point was raised by {d['lag_shift']:.2f} to "
                     f"their 2.5 % quantile (--detector temporal uses it too)")
    scale = d.get("tolerance_scale", 1.0)
    if scale > 1.0:
        lines.append(f"  the teacher's held-out losses are {scale:.2f}x as heavy-tailed as the "
                     f"chi-square rule assumes: the residual tolerances were widened by it "
                     f"(--outlier-rule gaussian keeps the rule)")
    kinematic = d.get("kinematic_scale", 1.0)
    if kinematic > 1.0:
        lines.append(f"  the teacher's key joints misfit their angles {kinematic:.2f}x as "
                     f"heavy-tailed as the chi-square rule assumes: the kinematic tolerance was "
                     f"widened by it (--outlier-rule gaussian keeps the rule)")
    return lines


def _removing_rounds(d: dict) -> int:
    """How many of auto's rounds removed something."""
    return sum(r["chosen"] != "none" for r in d.get("choice_rounds", []))


def _round_lines(d: dict) -> list[str]:
    """What the rounds after the first chose, and why they stopped."""
    rounds, lines = d["choice_rounds"], []
    for number, later in enumerate(rounds[1:], start=2):
        if later["chosen"] == "none":
            lines.append(f"  round {number}, the policy re-fitted without them: no removal "
                         f"beat removing nothing more beyond chance ({later['refits']} re-fits)"
                         f": stopped")
        else:
            lines.append(f"  round {number}, the policy re-fitted without them: "
                         f"{later['chosen']} at alpha {later['alpha']:g} "
                         f"({later['n_removed']} more rows; validation loss "
                         f"{later['validation_loss_none']:.6g} removing nothing more, "
                         f"{later['validation_loss_chosen']:.6g} chosen)")
    if len(rounds) > 1:
        if rounds[-1]["chosen"] != "none":
            lines.append(f"  stopped at the most rounds, {len(rounds)} (--rounds)")
        lines.append(f"  {d['n_removed_chosen']} rows removed in all; the rest are ranked by "
                     f"{d['scored_by']}, as the last removing round scored them")
    return lines


#: Why a row the teacher's verdict removes is removed.
VERDICT_REASON = "the teacher's verdict"


def removal_why(data: DemoSet, outcome, decisions=None) -> np.ndarray:
    """Per row [N], why the handling removes it: the teacher's verdict, else ``auto``'s round
    and choice (:func:`~demoscrub.detectors.select.removal_reasons`), else the strategy."""
    from demoscrub.pipeline import item_keys

    h = outcome.handling
    rule = f"Algorithm 1 at alpha {outcome.alpha:g}" if h.strategy == "algorithm1" else h.strategy
    reasons = outcome.scores.reasons
    why = np.full(len(data), rule, dtype=object)
    if reasons is not None:
        why = np.where(reasons != "", reasons, why)
    if decisions is not None:
        labels = outcome.group_labels
        unit = "demonstration" if labels is None else "episode"
        _, remove = decisions.masks(item_keys(data, labels), unit)
        forced = remove if labels is None else np.isin(data.labels("episode"), labels[remove])
        why[forced] = VERDICT_REASON
    return why


def removal_log(data: DemoSet, outcome, decisions=None) -> pd.DataFrame:
    """One line per removed demonstration, in removal order (episodes: every row of each), with
    why it is removed (:func:`removal_why`)."""
    h = outcome.handling
    why = removal_why(data, outcome, decisions)
    if outcome.group_labels is None:
        rows = h.removed
        frame = {"order": np.arange(1, len(rows) + 1), "row": rows}
        if data.ids is not None:
            frame["id"] = data.ids[rows]
        if data.episodes is not None:
            frame["episode"] = data.episodes[rows]
        frame["score"] = outcome.scores.score[rows]
        frame["why"] = why[rows]
        return pd.DataFrame(frame)
    episodes = data.labels("episode")
    parts = []
    for order, g in enumerate(h.removed, start=1):
        rows = np.flatnonzero(episodes == outcome.group_labels[g])
        part = {
            "order": order,
            "episode": outcome.group_labels[g],
            "row": rows,
            "episode_score": outcome.group_scores[g],
            "score": outcome.scores.score[rows],
            "why": why[rows],
        }
        if data.ids is not None:
            part["id"] = data.ids[rows]
        parts.append(pd.DataFrame(part))
    columns = ["order", "episode", "row", "id", "episode_score", "score", "why"]
    if not parts:
        return pd.DataFrame(columns=[c for c in columns if c != "id" or data.ids is not None])
    return pd.concat(parts, ignore_index=True)


@click.command(cls=Command)
@click.argument("policy_path", metavar="POLICY", type=Input(dir_okay=False))
@click.argument("test_path", metavar="TEST", type=Input())
@click.option(
    "--pcr-threshold",
    default=DEFAULT_PCR_THRESHOLD,
    show_default=True,
    type=Finite(min=0, min_open=True),
    help="PCR counts a test demonstration as correct within this Euclidean distance.",
)
@click.option(
    "--errors",
    "errors_path",
    type=Output(suffixes=(".csv",)),
    help="Write each test demonstration's Euclidean error to this CSV.",
)
@columns_options
@selection_options
@click.option("--json", "as_json", is_flag=True, help="Print a machine-readable summary on stdout.")
def evaluate(
    policy_path,
    test_path,
    pcr_threshold,
    errors_path,
    state_cols,
    action_cols,
    obs_keys,
    action_key,
    mask,
    episodes,
    as_json,
):
    """PCR and MSE of a saved POLICY on the test set TEST (limiting filter applied).

    TEST's columns are matched to the policy's by name; it may be a table or an episodic data
    set, like TRAIN."""
    policy: TrainedPolicy = load_policy(policy_path)
    test = load_set(
        test_path, state_cols=state_cols, action_cols=action_cols, obs_keys=obs_keys,
        action_key=action_key, mask=mask, episodes=episodes,
    ).aligned(policy.state_names, policy.action_names, f"the policy {policy_path}")
    _check_values(test)
    predicted = policy.predict(test.states)
    if not np.isfinite(predicted).all():
        raise DemoscrubError(
            f"{test_path}: the policy's predictions are not finite; its values are too large "
            "for the policy"
        )
    score, error = pcr(predicted, test.actions, pcr_threshold), action_mse(predicted, test.actions)
    with all_or_nothing() as staging:
        if errors_path:
            frame = {"row": np.arange(len(test))}
            if test.ids is not None:
                frame["id"] = test.ids
            frame["error"] = euclidean_errors(predicted, test.actions)
            _write_frame(pd.DataFrame(frame), staging.file(errors_path))
    summary = {"pcr": score, "mse": error, "pcr_threshold": pcr_threshold, "n_test": len(test)}
    _emit(
        summary,
        as_json,
        [
            f"PCR {score:.2f} % (threshold {pcr_threshold}), MSE {error:.6g} "
            f"on {len(test)} test demonstrations"
        ],
    )
