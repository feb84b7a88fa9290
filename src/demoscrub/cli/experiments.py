"""Experiment commands: generate the Nao behaviour-imitation benchmark (``benchmark``) and run
the paper's experiments on it into a report (``reproduce``)."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import click

from demoscrub.atomic import all_or_nothing
from demoscrub.cli.options import comma_list
from demoscrub.detectors.registry import DEFAULT_DETECTOR
from demoscrub.errors import DemoscrubError
from demoscrub.experiments.generator import (
    DEFAULT_REGIMES,
    ERROR_KINDS,
    REGIMES,
    check_errors,
    check_per_view,
    generate_benchmark,
    write_benchmark,
)
from demoscrub.experiments.views import MAX_VIEWS
from demoscrub.policies.nao_imitation import NaoImitationPolicy
from demoscrub.progress import progress_bar


@click.group("benchmark")
def benchmark() -> None:
    """Generate benchmark data sets."""


@benchmark.command("nao-imitation")
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Folder to write into; each regime gets a subfolder (DIR/iid, DIR/sessions).")
@click.option("--regime", type=click.Choice([*REGIMES, "both"]), default="both", show_default=True,
              help="iid: every demonstration independent; sessions: recorded in sessions, "
              "reference and test sets with other performers; mocap: real human motion capture "
              "(pybullet's clips) recorded in sessions; both: iid and sessions.")
@click.option("--small", is_flag=True, help="720 training, 240 reference and 240 test "
              "demonstrations instead of the paper's 7200, 2292 and 2214.")
@click.option("--seed", default=0, show_default=True, help="Seed of every random choice.")
@click.option("--errors", default="glitch", show_default=True,
              help="Kinds of misleading demonstrations, comma-separated, mixed in about equal "
              f"shares: {', '.join(ERROR_KINDS)} (lag: sessions regime only; see "
              "docs/benchmark.md).")
@click.option("--views", default=1, show_default=True, type=click.IntRange(1, MAX_VIEWS),
              help="Camera views of each moment, one row each sharing the recorded action; "
              "an error of one image is in one view only (docs/benchmark.md).")
@click.option("--per-view", is_flag=True,
              help="With --views: errors of one image (glitch, swap, snap) fall on single "
              "views, the misleading shares count rows, and a moment can have several wrong "
              "views.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
def nao_imitation(out_dir: Path, regime: str, small: bool, seed: int, errors: str,
                  views: int, per_view: bool, quiet: bool) -> None:
    """The behaviour-imitation task of the paper, simulated: keypoints of a performer -> 8 Nao arm
    angles; clean and 2-32 % misleading training sets, a teacher's reference and test sets."""
    if out_dir.exists() and not out_dir.is_dir():
        raise DemoscrubError(f"--out {out_dir}: exists and is not a folder")
    regimes = DEFAULT_REGIMES if regime == "both" else (regime,)
    kinds = tuple(comma_list(errors))
    try:
        for name in regimes:
            check_errors(kinds, name)
    except DemoscrubError as exc:
        raise DemoscrubError(f"--errors: {exc}") from None
    if per_view:
        try:
            check_per_view(kinds, views)
        except DemoscrubError as exc:
            raise DemoscrubError(f"--per-view: {exc}") from None
    benches = {}
    with progress_bar("nao-imitation", total=len(regimes), quiet=quiet) as bar:
        for name in regimes:
            bar.update(info=name)
            benches[name] = generate_benchmark(name, small=small, seed=seed, errors=kinds,
                                               views=views, per_view=per_view)
            bar.advance()
    # Every regime's folder or none: a failure in the second leaves no half of the first.
    with all_or_nothing() as staging:
        paths = {name: write_benchmark(bench, out_dir / name, staging)
                 for name, bench in benches.items()}
    for name, bench in benches.items():
        click.echo(f"{out_dir / name}: {len(paths[name])} files (train {len(bench.clean)}, "
                   f"reference {len(bench.reference)}, test {len(bench.test)})")


@click.command("reproduce")
@click.option("--out", "out_dir", default=Path("out/reproduce"), show_default=True,
              type=click.Path(path_type=Path),
              help="Folder for report.md, report.html, results.json and figures/.")
@click.option("--quick", is_flag=True,
              help="Small sets (720 training, 240 reference, 240 test) and smaller training "
              "budgets: well under a minute, for tests.")
@click.option("--seed", default=0, show_default=True,
              help="Seed of the benchmark and of every random choice of the experiments.")
@click.option("--regime", type=click.Choice([*REGIMES, "both"]), default="both",
              show_default=True, help="Which recording regime(s) to run (both: iid and sessions).")
@click.option("--policy", default=NaoImitationPolicy.name, show_default=True,
              help="Policy to derive (nao-imitation, mlp, convnet, linear).")
@click.option("--detector", default=DEFAULT_DETECTOR, show_default=True,
              help="Detector that scores the training demonstrations.")
@click.option("--errors", metavar="KIND,KIND,...",
              help="Add the error-kind study for these kinds of misleading demonstrations, "
              f"comma-separated ({', '.join(ERROR_KINDS)}): each alone and, with several, all "
              "mixed, on the small sets: a table, a figure and error_kinds.csv in the report "
              "(lag: not in iid; see docs/benchmark.md).")
@click.option("--compare-policies", is_flag=True,
              help="In the error-kind study, also the policies without gradients with their "
              "detectors (knn with knn-shapley, forest with cv-residual), each judged against "
              "its own oracle. Needs --errors.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bars.")
@click.option("--json", "as_json", is_flag=True,
              help="Print the headline as JSON instead of a table.")
def reproduce(out_dir: Path, quick: bool, seed: int, regime: str, policy: str, detector: str,
              errors: str | None, compare_policies: bool, quiet: bool, as_json: bool) -> None:
    """Run the paper's experiments (Table III-IV, Fig. 3-8, baselines, detection quality,
    influence fidelity, alpha selection) on the generated benchmark and write a report.

    Prints the headline: test PCR before, after and for the oracle per training set, the
    detection AUROC, and the alpha chosen without the test set.
    """
    from demoscrub.experiments.reproduce import check_error_kinds
    from demoscrub.report import headline_json, headline_text
    from demoscrub.report import reproduce as run
    from demoscrub.report.pages import jsonable

    regimes = DEFAULT_REGIMES if regime == "both" else (regime,)
    kinds = None
    if errors is not None:
        try:
            kinds = check_error_kinds(comma_list(errors), regimes)
        except DemoscrubError as exc:
            raise DemoscrubError(f"--errors: {exc}") from None
    command = shlex.join(["demoscrub", "reproduce", "--out", str(out_dir), "--seed", str(seed),
                          "--regime", regime, "--policy", policy, "--detector", detector]
                         + (["--quick"] if quick else [])
                         + ([] if kinds is None else ["--errors", ",".join(kinds)])
                         + (["--compare-policies"] if compare_policies else []))
    if compare_policies and kinds is None:
        raise DemoscrubError("--compare-policies: it adds to the error-kind study; give --errors "
                             "KIND,... too")
    results = run(out_dir, regimes=regimes, quick=quick, seed=seed, policy=policy,
                  detector=detector, error_kinds=kinds, compare_policies=compare_policies,
                  quiet=quiet, command=command)
    also = "report.md, results.json" + ("" if kinds is None else ", error_kinds.csv")
    click.echo(f"report: {out_dir / 'report.html'} (and {also})", err=True)
    if as_json:
        click.echo(json.dumps(jsonable(headline_json(results)), indent=1))
    else:
        click.echo(headline_text(results), nl=False)
