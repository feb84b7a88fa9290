"""Leaving the process where libqi was loaded."""

from __future__ import annotations

import os
import sys


def leave(status: int | str | None) -> None:
    """Exit now with ``status`` (as :class:`SystemExit` reads it), skipping the interpreter's
    shutdown. libqi's worker threads can still be inside Python while the interpreter finalises,
    which hangs or aborts the process; once every output is written and the qi session is closed
    (or given up on), nothing is left to clean up."""
    if status is None:
        code = 0
    elif isinstance(status, int):
        code = status
    else:
        print(status, file=sys.stderr)
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
