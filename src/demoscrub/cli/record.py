"""``demoscrub record``: build a demonstration set from a performer's frames and taught angles."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path

import click

from demoscrub.cli.options import Finite
from demoscrub.cli.paths import Command, Input, Output
from demoscrub.cli.signals import Terminated
from demoscrub.data.io import TABLE_SUFFIXES, write_demoset
from demoscrub.errors import DemoscrubError
from demoscrub.progress import Bar, progress_bar
from demoscrub.robot.perception.sources import Frame, open_source
from demoscrub.robot.recording import read_angles, record_demonstrations, robot_angles

#: Skipped frames listed one per line before the rest are only counted.
LISTED_SKIPS = 20


def _advancing(frames: Iterable[Frame], bar: Bar) -> Iterator[Frame]:
    for frame in frames:
        yield frame
        bar.advance()


@click.command(cls=Command)
@click.argument("source", type=Input())
@click.option("--angles", "angles_path", type=Input(dir_okay=False, path_type=Path),
              help="CSV of taught angles: frame (optional) + the 8 arm joint names, radians.")
@click.option("--robot", "robot_url", help="Read the angles from a robot, e.g. tcp://nao.local:9559.")
@click.option("--out", required=True,
              type=Output(suffixes=TABLE_SUFFIXES, path_type=Path),
              help="Demonstration set to write (.csv, .parquet or .npz).")
@click.option("--episode", default=None, help="Episode label for every recorded demonstration.")
@click.option("--min-confidence", default=0.3, show_default=True, type=Finite(0, 1),
              help="Joints below this confidence count as missing.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def record(source, angles_path, robot_url, out, episode, min_confidence, quiet):
    """Record demonstrations: key joints of each frame of SOURCE (an image, a folder of images or
    OpenPose JSON files, a video, or webcam:N) paired with the angles a human taught for it.
    Ctrl-C ends a live recording and keeps what was recorded; so do SIGTERM and SIGHUP, after
    which the exit status is 128 + the signal's number."""

    if (angles_path is None) == (robot_url is None):
        raise DemoscrubError("give exactly one of --angles FILE or --robot URL")
    frames = open_source(source)
    table = read_angles(angles_path) if angles_path is not None else None
    with contextlib.ExitStack() as stack:
        if table is not None:
            angles_for = table.lookup
        else:
            angles_for = stack.enter_context(robot_angles(robot_url))
        estimate = None
        if not frames.gives_keypoints:
            from demoscrub.robot.perception.mediapipe_pose import MediaPipePose

            estimator = MediaPipePose(static_image_mode=not frames.continuous)
            estimate = stack.enter_context(estimator).estimate
        bar = stack.enter_context(progress_bar("recording", frames.frame_count, quiet))
        result = record_demonstrations(
            _advancing(frames, bar), angles_for, estimate, episode, min_confidence
        )
    terminated = isinstance(result.interruption, Terminated)
    if result.interrupted and not terminated:
        click.echo(f"stopped by Ctrl-C after {len(result.labels)} frames", err=True)
    for _, reason in result.skipped[:LISTED_SKIPS]:
        click.echo(f"skipped {reason}", err=True)
    if len(result.skipped) > LISTED_SKIPS:
        click.echo(f"... and {len(result.skipped) - LISTED_SKIPS} more skipped", err=True)
    if result.crowded:
        click.echo(
            f"{len(result.crowded)} frames showed several people; the most confident one was used "
            f"(first: {result.crowded[0]})",
            err=True,
        )
    if table is not None:
        unused = table.unmatched(result.labels)
        if unused:
            click.echo(
                f"{len(unused)} rows of {table.source} matched no frame (first: {unused[0]})",
                err=True,
            )
    if result.demoset is not None:
        write_demoset(result.demoset, out)
        click.echo(
            f"recorded {len(result.demoset)} demonstrations from {len(result.labels)} frames "
            f"({len(result.skipped)} skipped) -> {out}"
        )
    if terminated:
        kept = f"{out} not written" if result.demoset is None else f"what was recorded is in {out}"
        click.echo(
            f"demoscrub: stopped by {result.interruption} after {len(result.labels)} frames; "
            f"{kept}",
            err=True,
        )
        sys.exit(128 + result.interruption.signum)
    if result.demoset is None:
        raise DemoscrubError(
            f"{source}: no frame could be recorded ({len(result.labels)} frames, "
            f"{len(result.skipped)} skipped)"
        )
