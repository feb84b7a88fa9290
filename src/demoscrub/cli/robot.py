"""``demoscrub imitate`` (drive a Nao with a policy) and ``demoscrub sim-nao`` (a simulated Nao)."""

from __future__ import annotations

import contextlib
import shutil
import signal
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import click

from demoscrub.atomic import atomic_path
from demoscrub.cli.options import Finite
from demoscrub.cli.paths import Command, Input, Output
from demoscrub.cli.process import leave
from demoscrub.cli.signals import Terminated
from demoscrub.nao.keypoints import Keypoints
from demoscrub.progress import progress_bar
from demoscrub.robot.bridge import NaoBridge, close_within
from demoscrub.robot.imitation import STOP_SIGNALS, FrameOutcome, imitate, robot_policy
from demoscrub.robot.perception.sources import Frame, open_source
from demoscrub.robot.sim import SimulatedMotion, SimulatedRobot, posture_changes, serve

#: Held frames explained one per line before the rest are only counted.
LISTED_HOLDS = 20
RENDER_SUFFIXES = (".png", ".gif")


def _keypoints(
    frames: Iterable[Frame], estimate: Callable[..., Keypoints] | None
) -> Iterator[tuple[str, Keypoints]]:
    for label, item in frames:
        yield label, item if isinstance(item, Keypoints) else estimate(item, source=label)


@click.command("imitate", cls=Command)
@click.option("--policy", "policy_path", required=True,
              type=Input(exists=True, dir_okay=False, path_type=Path),
              help="The trained policy file (from demoscrub's policy derivation).")
@click.argument("source", type=Input())
@click.option("--robot", "robot_url", required=True,
              help="NAOqi address (tcp://HOST:9559, or HOST), or 'sim' for a simulated Nao here.")
@click.option("--speed", default=0.2, show_default=True, type=Finite(0, 1, min_open=True),
              help="fractionMaxSpeed of every command, in (0, 1].")
@click.option("--max-delta", default=0.3, show_default=True, type=Finite(min=0, min_open=True),
              help="Largest change of any joint from one frame to the next (rad).")
@click.option("--min-confidence", default=0.3, show_default=True, type=Finite(0, 1),
              help="Joints below this confidence count as missing (the frame is held).")
@click.option("--settle", default=3.0, show_default=True, type=Finite(min=0),
              help="Seconds allowed after the last frame to reach its pose (a photo is one frame).")
@click.option("--render", "render_path", type=Output(suffixes=RENDER_SUFFIXES, path_type=Path),
              help="Picture of the run: .png (last frame beside the robot's final posture) or "
                   ".gif (every frame beside its command).")
@click.option("--timeout", default=5.0, show_default=True, type=Finite(min=0, min_open=True),
              help="Seconds to wait for the robot to connect and to answer each call.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def imitate_command(policy_path, source, robot_url, speed, max_delta, min_confidence, settle,
                    render_path, timeout, quiet):
    """Imitate the performer in SOURCE (an image, a folder of images or OpenPose JSON files, a
    video, or webcam:N) with a Nao: key joints -> policy -> limiting filter -> safety -> robot,
    frame by frame. The robot wakes up first and rests at the end, also on Ctrl-C, SIGTERM and
    SIGHUP (after those two the exit status is 128 + the signal's number)."""
    from demoscrub.policies.io import load_policy

    trained = load_policy(policy_path)
    policy = robot_policy(trained.predict, trained.state_names, trained.action_names,
                          str(policy_path))
    frames = open_source(source)
    animate = render_path is not None and render_path.suffix.lower() == ".gif"
    animation: list = []
    held: list[str] = []
    adjusted = 0

    def report(outcome: FrameOutcome) -> None:
        nonlocal adjusted
        decision = outcome.decision
        if not decision.send:
            held.append(outcome.label)
            if len(held) <= LISTED_HOLDS:
                click.echo(f"held {outcome.label}: {'; '.join(decision.reasons)}", err=True)
        elif decision.reasons:
            adjusted += 1
        if animate:
            animation.append((outcome.label, outcome.keypoints, decision.angles))
        bar.advance()

    with contextlib.ExitStack() as stack:
        if robot_url == "sim":
            robot = SimulatedRobot()
        else:
            robot = stack.enter_context(NaoBridge(robot_url, timeout=timeout))
        estimate = None
        if not frames.gives_keypoints:
            from demoscrub.robot.perception.mediapipe_pose import MediaPipePose

            estimator = MediaPipePose(static_image_mode=not frames.continuous)
            estimate = stack.enter_context(estimator).estimate
        bar = stack.enter_context(progress_bar("imitating", frames.frame_count, quiet))
        result = imitate(
            _keypoints(frames, estimate), policy, robot, speed, max_delta, min_confidence, settle,
            on_frame=report,
        )
    if len(held) > LISTED_HOLDS:
        click.echo(f"... and {len(held) - LISTED_HOLDS} more frames held", err=True)
    terminated = isinstance(result.interruption, Terminated)
    if result.interrupted and not terminated:
        click.echo("stopped by Ctrl-C; the robot rested", err=True)
    if render_path is not None:
        from demoscrub.robot import render

        if animate and not animation:
            click.echo(f"no frames to animate: {render_path} not written", err=True)
        else:
            if animate:
                render.write_gif(render_path, animation, min_confidence=min_confidence)
            else:
                render.write_png(render_path, result.final_pose, result.last_keypoints,
                                 min_confidence=min_confidence,
                                 title=f"{robot.url}: final posture")
            click.echo(f"wrote {render_path}", err=True)
    click.echo(
        f"{result.frames} frames, {result.commands} commands sent ({adjusted} adjusted by the "
        f"safety layer), {len(held)} held; {result.frames_per_second:.1f} frames per second"
    )
    if terminated:
        click.echo(f"demoscrub: stopped by {result.interruption}; the robot rested", err=True)
        sys.exit(128 + result.interruption.signum)


@click.command("sim-nao")
@click.option("--port", default=9559, show_default=True, type=click.IntRange(0, 65535),
              help="TCP port to serve on; 0 picks a free one.")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to listen on (0.0.0.0 for every interface).")
@click.option("--render-dir", type=click.Path(file_okay=False, path_type=Path),
              help="Write DIR/posture_NNNNNN.png whenever the posture changes; DIR/posture.png "
                   "is always the latest.")
@click.option("--render-every", default=0.5, show_default=True,
              type=Finite(min=0, min_open=True),
              help="Seconds between checks of the posture for --render-dir.")
def sim_nao_command(port, host, render_dir, render_every):
    """Serve a simulated Nao (ALMotion over qi, like NAOqi on a robot) until Ctrl-C (exit status
    0), SIGTERM or SIGHUP (128 + the signal's number)."""

    # A shell starts background jobs with SIGINT ignored, and Python then never raises
    # KeyboardInterrupt: take Ctrl-C (and the SIGINT a supervisor sends) back explicitly.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    motion = SimulatedMotion()
    session, url = serve(port, host, motion)
    status = 0
    try:
        click.echo(f"simulated Nao serving ALMotion at {url}; Ctrl-C stops it", err=True)
        if render_dir is None:
            while True:
                time.sleep(3600)
        from demoscrub.robot.render import write_png

        for index, (seconds, pose) in enumerate(posture_changes(motion, render_every)):
            snapshot = render_dir / f"posture_{index:06d}.png"
            write_png(snapshot, pose, title=f"simulated Nao at {seconds:.1f} s")
            with atomic_path(render_dir / "posture.png") as latest:
                shutil.copyfile(snapshot, latest)
    except KeyboardInterrupt as stop:
        if isinstance(stop, Terminated):
            status = 128 + stop.signum
            click.echo(f"simulated Nao stopped by {stop}", err=True)
        else:
            click.echo("simulated Nao stopped", err=True)
    finally:
        # Stopping already: a second signal must neither skip the close nor print a traceback.
        for signum in STOP_SIGNALS:
            signal.signal(signum, signal.SIG_IGN)
        close_within(session, SESSION_CLOSE_SECONDS)
    leave(status)


#: The longest sim-nao waits for its qi session to close once stopped: shorter than a client's
#: :data:`~demoscrub.robot.bridge.CLOSE_SECONDS`, because a stopped simulator has no robot left to
#: rest (docs/robot.md: it leaves within 3 s of the signal).
SESSION_CLOSE_SECONDS = 3.0
