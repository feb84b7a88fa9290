"""The ``demoscrub`` command line: one thin function per command, user errors as one line."""

from __future__ import annotations

import sys
import warnings

import click
import numpy as np

from demoscrub.cli.signals import Terminated, take_termination_signals
from demoscrub.errors import DemoscrubError


class Group(click.Group):
    """Turns a :class:`DemoscrubError` into one line on stderr and exit status 2; Ctrl-C,
    SIGTERM and SIGHUP into an orderly exit (128 + the signal's number)."""

    def invoke(self, ctx: click.Context):
        take_termination_signals()
        try:
            # Overflow and invalid-value warnings are not the user's to read: a result they
            # spoil is refused with a message of its own.
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                return super().invoke(ctx)
        except DemoscrubError as exc:
            click.echo(f"demoscrub: error: {exc}", err=True)
            sys.exit(2)
        except Terminated as exc:
            click.echo(f"demoscrub: stopped by {exc}", err=True)
            sys.exit(128 + exc.signum)
        except KeyboardInterrupt:
            click.echo("demoscrub: interrupted", err=True)
            sys.exit(130)


@click.group(cls=Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="demoscrub")
def cli() -> None:
    """Find and remove the bad demonstrations in a learning-from-demonstration training set.

    A policy is derived once from the training set; each training demonstration's influence on the
    loss over a teacher's reference set is computed with influence functions (positive = helpful,
    negative = bad); Algorithm 1 removes the most negative ones until the negative-influence
    proportion r falls to alpha.
    """


def _register() -> None:
    from demoscrub.cli import core, experiments, record, review, robot

    for command in (
        core.train,
        core.influence,
        core.clean,
        core.evaluate,
        review.review,
        experiments.benchmark,
        record.record,
        robot.imitate_command,
        robot.sim_nao_command,
        experiments.reproduce,
    ):
        cli.add_command(command)


_register()


def main() -> None:
    """The ``demoscrub`` program. A run that loaded libqi (the robot commands) leaves without the
    interpreter's shutdown, which libqi's threads can hang (see ``cli.process.leave``)."""
    try:
        cli(prog_name="demoscrub")
        status = 0
    except SystemExit as done:
        status = done.code
    if "qi" in sys.modules:
        from demoscrub.cli.process import leave

        leave(status)
    sys.exit(status)
