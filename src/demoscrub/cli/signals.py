"""SIGTERM and SIGHUP handled like Ctrl-C, so that the same cleanup runs for all three."""

from __future__ import annotations

import signal
import threading


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised like Ctrl-C so that every cleanup that Ctrl-C runs (temporary
    files removed, the robot rested) runs for them too."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _terminate(signum, _frame) -> None:
    raise Terminated(signum)


def take_termination_signals() -> None:
    """Turn SIGTERM and SIGHUP into :class:`Terminated` (only the main thread may)."""
    if threading.current_thread() is not threading.main_thread():
        return
    for signum in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, _terminate)
