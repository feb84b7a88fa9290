"""``demoscrub review``: serve the page on which a teacher keeps or removes what was flagged."""

from __future__ import annotations

import secrets
import socket

import click
import pandas as pd

from demoscrub.cli.core import (
    _check_values,
    _emit,
    _policy,
    columns_options,
    common_options,
    detector_option,
    detector_options,
    influence_options,
    policy_options,
)
from demoscrub.cli.options import Finite
from demoscrub.cli.paths import Command, Input, Output
from demoscrub.cli.sources import dataset_options, load_set, load_sets
from demoscrub.errors import DemoscrubError


def _require_extra() -> None:
    try:
        import jinja2  # noqa: F401
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError as exc:
        raise DemoscrubError(
            f"demoscrub review needs the extra demoscrub[review] ({exc.name} is missing): "
            "pip install 'demoscrub[review]'"
        ) from exc


def _bind(host: str, port: int) -> socket.socket:
    """A listening socket, so the address it got is known before serving (``--port 0``)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except OSError as exc:
        raise DemoscrubError(f"--host {host}: {exc.strerror or exc}") from exc
    family, kind, proto, _, address = infos[0]
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(address)
    except OSError as exc:
        sock.close()
        raise DemoscrubError(f"cannot serve on {host}:{port}: {exc.strerror or exc}") from exc
    sock.listen(128)
    return sock


@click.command(cls=Command)
@click.argument("train_path", metavar="TRAIN", type=Input())
@click.argument("ref_path", metavar="[REF]", type=Input(), required=False)
@click.option(
    "--scores",
    "scores_path",
    type=Input(dir_okay=False),
    help="Review the scores of this CSV written by influence (row, id, score) instead of "
    "scoring TRAIN against REF.",
)
@click.option(
    "--decisions",
    "decisions_path",
    type=Output(suffixes=(".json", ".csv")),
    default="decisions.json",
    show_default=True,
    help="The teacher's verdicts (JSON or CSV), saved after every one; an existing file is "
    "continued. clean --decisions honours them.",
)
@click.option(
    "--rerun",
    "rerun_path",
    type=Output(suffixes=(".rrd",)),
    default=None,
    help="Write each episode's key joints, recorded and predicted angles (or states and "
    "actions) and per-frame scores, flagged frames marked, to this Rerun file and exit "
    "without serving the page (extra demoscrub[rerun]).",
)
@click.option("--port", type=click.IntRange(0, 65535), default=8765, show_default=True,
              help="Port to serve on (0: any free one).")
@click.option(
    "--host",
    default="127.0.0.1",
    show_default=True,
    help="Address to serve on. Any address but loopback prints an access token that every "
    "request must carry.",
)
@click.option(
    "--alpha",
    default=None,
    type=Finite(0, 1),
    help="Threshold of r for Algorithm 1's proposal (default as in clean).",
)
@click.option(
    "--group-by",
    type=click.Choice(("episode", "none")),
    default=None,
    help="Review whole episodes. Default as in clean: episodes for robomimic/LeRobot/Minari, "
    "single demonstrations for tables.",
)
@click.option("--aggregate", type=click.Choice(("sum", "mean")), default="sum",
              show_default=True, help="An episode's score from its demonstrations'.")
@detector_option
@columns_options
@dataset_options
@policy_options
@influence_options
@common_options
def review(
    train_path,
    ref_path,
    scores_path,
    decisions_path,
    rerun_path,
    port,
    host,
    alpha,
    group_by,
    aggregate,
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
    refits,
    neighbours,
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
    """Serve a page on which a teacher reviews what the detector flags in TRAIN.

    The demonstrations (or episodes) are listed most negative first, each with a picture of what
    was recorded, and Algorithm 1's proposal marked; the keys j/k move, x removes, a keeps,
    u undoes. Scores come from scoring TRAIN against REF (as clean does) or from --scores.
    With --rerun the review is written to a Rerun file instead of served."""
    if rerun_path is None:
        _require_extra()
    else:
        from demoscrub.review.rerun import require_rerun

        require_rerun()
    from demoscrub.pipeline import PAPER_ALPHA, default_grouping
    from demoscrub.pipeline import clean as run_clean
    from demoscrub.review.items import rank_items, reasons_from_table, scores_from_table
    from demoscrub.review.pictures import Pictures
    from demoscrub.review.session import DecisionStore, ReviewSession

    ctx = click.get_current_context()
    policy_given = ctx.get_parameter_source("policy_spec") == click.core.ParameterSource.COMMANDLINE
    if scores_path and (ref_path or ref_mask or ref_episodes):
        raise DemoscrubError("--scores replaces the reference set: give REF or --scores, not both")
    options = detector_options(detector)
    if scores_path:
        data = load_set(train_path, state_cols=state_cols, action_cols=action_cols,
                        obs_keys=obs_keys, action_key=action_key, mask=train_mask,
                        episodes=train_episodes)
        reference = None
    else:
        sets = load_sets(
            train_path, ref_path, state_cols=state_cols, action_cols=action_cols,
            obs_keys=obs_keys, action_key=action_key, train_mask=train_mask, ref_mask=ref_mask,
            train_episodes=train_episodes, ref_episodes=ref_episodes,
        )
        data, reference = sets.train, sets.reference
    grouping = {None: default_grouping(data), "none": None}.get(group_by, group_by)
    if grouping == "episode" and data.episodes is None:
        raise DemoscrubError(f"{data.source}: --group-by episode needs an 'episode' column")
    _check_values(data, *([reference] if reference is not None else []))
    if scores_path:
        try:
            table = pd.read_csv(scores_path)
        except (OSError, ValueError) as exc:
            raise DemoscrubError(f"{scores_path}: cannot read the scores ({exc})") from exc
        scores = scores_from_table(table, data, scores_path)
        reasons = reasons_from_table(table)
        alpha = PAPER_ALPHA if alpha is None else alpha
        scored_by = f"the scores of {scores_path}"
        policy = (
            _policy(policy_spec, data, l2, seed, limits_path, max_iter, quiet, policy_params)[0]
            if policy_given else None
        )
    else:
        policy = _policy(
            policy_spec, data, l2, seed, limits_path, max_iter, quiet, policy_params
        )[0]
        outcome = run_clean(
            data, reference, policy, detector=detector, alpha=alpha, group_by=grouping,
            aggregate=aggregate, seed=seed, quiet=quiet, detector_options=options,
        )
        scores, alpha = outcome.scores.score, outcome.alpha
        reasons = outcome.scores.reasons
        scored_by = outcome.scores.diagnostics.get("scored_by", detector)
    ranked = rank_items(data, scores, alpha=alpha, group_by=grouping, aggregate=aggregate,
                        detector=scored_by, reasons=reasons)
    predicted = None if policy is None else policy.predict(data.states)
    if rerun_path is not None:
        from demoscrub.review.rerun import export

        series = export(data, ranked, predicted, rerun_path)
        flagged = int(ranked.flagged_rows.sum())
        _emit(
            {"rerun": str(rerun_path), "episodes": len(series.episodes), "frames": len(data),
             "flagged_frames": flagged, "detector": scored_by, "alpha": alpha},
            as_json,
            [f"{len(ranked.items)} {ranked.unit}s ranked by {scored_by}; wrote "
             f"{len(series.episodes)} episodes, {flagged} frames flagged, to {rerun_path} "
             f"(open it with: rerun {rerun_path})"],
        )
        return
    from demoscrub.review.app import create_app, is_loopback

    store = DecisionStore(decisions_path, ranked)
    session = ReviewSession(
        ranked, data, store, Pictures(ranked, data, predicted),
        {"train": str(train_path), "reference": str(ref_path or "")},
    )
    token = None if is_loopback(host) else secrets.token_urlsafe(24)
    sock = _bind(host, port)
    bound_port = sock.getsockname()[1]
    shown_host = f"[{host}]" if ":" in host else host
    address = f"http://{shown_host}:{bound_port}/" + (f"?token={token}" if token else "")
    click.echo(
        f"{len(ranked.items)} {ranked.unit}s ranked by {scored_by}; Algorithm 1 at alpha "
        f"{alpha:g} removes {ranked.n_proposed}; {len(store.verdicts())} already judged in "
        f"{decisions_path}"
    )
    click.echo(f"review at {address}  (Ctrl-C to stop)")
    if token:
        click.echo(f"access token: {token} (every request must carry it)")
    _serve(create_app(session, token), sock)


def _serve(app, sock: socket.socket) -> None:
    import uvicorn

    config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off")
    uvicorn.Server(config).run(sockets=[sock])
