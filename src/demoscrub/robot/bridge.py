"""The NAOqi bridge: ALMotion on a real (or simulated) Nao over the qi protocol.

Every call goes out as a qi future and waits at most a timeout, so a robot that stops answering
turns into :class:`RobotConnectionError` instead of a hang. qi cannot send numpy values, so
everything is converted to plain Python floats and strings here, at the boundary.
"""

from __future__ import annotations

import abc
import contextlib
import signal
import socket
import threading
import time
from collections.abc import Callable, Sequence
from types import ModuleType

import numpy as np

from demoscrub.errors import DemoscrubError

DEFAULT_PORT = 9559

#: Seconds allowed for NAOqi's handshake once the TCP connection stands, plus
#: HANDSHAKE_ROUND_TRIPS times what the TCP connection took (a slow link's round trip). NAOqi
#: answers in milliseconds; a server that accepts connections but does not speak qi never does.
HANDSHAKE_SECONDS = 1.5
HANDSHAKE_ROUND_TRIPS = 4

#: The longest :meth:`NaoBridge.close` waits for libqi to close a session. Closing joins libqi's
#: threads; on a loaded machine sim-nao's close was seen to take over 20 s, and nothing waits on
#: the session after a run, so it is left to finish on its own.
CLOSE_SECONDS = 5.0

# Messages libqi gives when the peer or its service went away, as opposed to a refused command.
_CONNECTION_LOST = (
    "Socket is not connected", "Service removed", "Session closed", "disconnected", "Future timeout"
)


class RobotConnectionError(DemoscrubError):
    """The robot could not be reached, or stopped answering during a run."""


#: The signals that stop a run (Ctrl-C, a supervisor's SIGTERM, a closed terminal's SIGHUP).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextlib.contextmanager
def signals_for_the_main_thread():
    """Threads started inside (libqi's) never take :data:`STOP_SIGNALS`: they inherit this
    thread's mask with the signals blocked, so the kernel can hand a stop only to the main thread,
    whose blocking read (a camera's next frame) it then interrupts. Without the block libqi's
    threads took the signals too. A signal arriving meanwhile waits until the block ends."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, before)


def require_qi() -> ModuleType:
    """Import the ``qi`` package, or say which extra installs it."""
    try:
        with signals_for_the_main_thread():
            import qi
    except ImportError as err:
        raise DemoscrubError(
            "talking to a Nao needs the qi package: pip install 'demoscrub[nao]'"
        ) from err
    # libqi warns on every start that no qi.Application exists; a library has none to create.
    qi.logging.setLevel(qi.logging.ERROR)
    return qi


def normalize_url(url: str) -> str:
    """Complete ``HOST`` or ``HOST:PORT`` to a qi URL, ``tcp://HOST:9559`` by default."""
    if not url or url.isspace():
        raise DemoscrubError("--robot needs an address such as tcp://192.168.1.10:9559 or 'sim'")
    if "://" not in url:
        url = f"tcp://{url}"
    scheme, rest = url.split("://", 1)
    if scheme not in ("tcp", "tcps"):
        raise DemoscrubError(f"robot URL {url!r}: expected tcp:// or tcps://")
    if ":" not in rest:
        rest = f"{rest}:{DEFAULT_PORT}"
    return f"{scheme}://{rest}"


def _host_port(url: str) -> tuple[str, int]:
    """Host and port of a URL completed by :func:`normalize_url` (IPv6 hosts in brackets)."""
    host, port = url.split("://", 1)[1].rsplit(":", 1)
    try:
        return host.strip("[]"), int(port)
    except ValueError as err:
        raise DemoscrubError(f"robot URL {url!r}: the port {port!r} is not a number") from err


def _floats(values: Sequence[float] | np.ndarray | float) -> list[float] | float:
    if np.ndim(values) == 0:
        return float(values)
    return [float(v) for v in np.asarray(values, dtype=float).ravel()]


class Robot(abc.ABC):
    """ALMotion calls in Python's terms (snake_case, numpy in and out, plain floats on the wire).

    Subclasses say how a call reaches ALMotion by overriding :meth:`_call`.
    """

    url: str

    def set_angles(
        self, names: Sequence[str], angles: Sequence[float] | np.ndarray, fraction_max_speed: float
    ) -> None:
        """Send target angles (radians) without waiting for the motion: ALMotion.setAngles."""
        self._call("setAngles", list(names), _floats(angles), float(fraction_max_speed))

    def get_angles(self, names: Sequence[str], use_sensors: bool = True) -> np.ndarray:
        """Measured (``use_sensors``) or commanded angles of ``names``: ALMotion.getAngles."""
        return np.asarray(self._call("getAngles", list(names), bool(use_sensors)), dtype=float)

    def set_stiffnesses(self, names: Sequence[str], values: Sequence[float] | float) -> None:
        """Set joint stiffness, 0 (free) to 1 (full torque): ALMotion.setStiffnesses."""
        self._call("setStiffnesses", list(names), _floats(values))

    def get_stiffnesses(self, names: Sequence[str]) -> np.ndarray:
        """Stiffness of ``names``: ALMotion.getStiffnesses."""
        return np.asarray(self._call("getStiffnesses", list(names)), dtype=float)

    def wake_up(self) -> None:
        """Stiffness on and the standing posture; blocks until done: ALMotion.wakeUp."""
        self._call("wakeUp", blocking=True)

    def rest(self) -> None:
        """The crouching posture and stiffness off; blocks until done: ALMotion.rest."""
        self._call("rest", blocking=True)

    @abc.abstractmethod
    def _call(self, method: str, *args, blocking: bool = False):
        """Call ALMotion's ``method``; ``blocking`` calls return only when the motion ends."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the robot; safe to call twice."""

    def __enter__(self) -> Robot:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


class NaoBridge(Robot):
    """ALMotion on the Nao at ``url`` over qi, with timeouts; use as a context manager.

    Parameters
    ----------
    url : str
        ``tcp://HOST:PORT`` of NAOqi (``HOST`` alone means port 9559).
    timeout : float
        Seconds to wait for the TCP connection, for ALMotion to be found and for each
        non-blocking call (NAOqi's handshake gets at most :data:`HANDSHAKE_SECONDS` and a few
        round trips of it).
    motion_timeout : float
        Seconds to wait for calls that block until a motion ends (``wakeUp``, ``rest``).
    """

    def __init__(
        self, url: str = "tcp://127.0.0.1:9559", timeout: float = 5.0, motion_timeout: float = 30.0
    ):
        self.url = normalize_url(url)
        self.timeout = timeout
        self.motion_timeout = motion_timeout
        self._session = None
        self._motion = None

    def connect(self) -> NaoBridge:
        """Open the session and find ALMotion, or raise :class:`RobotConnectionError`.

        The TCP connection may take up to ``timeout``; NAOqi's handshake after it gets
        :data:`HANDSHAKE_SECONDS` (and a few round trips), so a port where something other than
        NAOqi listens is reported within seconds, not after the whole timeout.
        """
        qi = require_qi()
        round_trip = self._reach()
        handshake = min(self.timeout, HANDSHAKE_SECONDS + HANDSHAKE_ROUND_TRIPS * round_trip)
        with signals_for_the_main_thread():
            session = qi.Session()
        try:
            with signals_for_the_main_thread():
                connecting = session.connect(self.url, _async=True)
            _wait(connecting, handshake, self._not_naoqi)
            with signals_for_the_main_thread():
                finding = session.service("ALMotion", _async=True)
            self._motion = _wait(finding, self.timeout, self._unreachable)
        except BaseException:
            close_within(session, CLOSE_SECONDS)
            raise
        self._session = session
        return self

    def _reach(self) -> float:
        """Open (and close) a plain TCP connection to the robot; returns the seconds it took."""
        host, port = _host_port(self.url)
        start = time.monotonic()
        try:
            with socket.create_connection((host, port), timeout=self.timeout):
                return time.monotonic() - start
        except TimeoutError as err:
            raise self._unreachable(f"no answer within {self.timeout:g} s") from err
        except OSError as err:
            raise self._unreachable(err.strerror or type(err).__name__) from err

    def _not_naoqi(self, why: str) -> RobotConnectionError:
        return RobotConnectionError(
            f"{self.url} accepts connections but does not answer like NAOqi ({why}); is this the "
            f"robot's NAOqi port (default {DEFAULT_PORT})?"
        )

    def _unreachable(self, why: str) -> RobotConnectionError:
        return RobotConnectionError(
            f"cannot reach a Nao at {self.url} ({why}); is the robot on and NAOqi listening? "
            "('demoscrub sim-nao' serves a simulated one)"
        )

    def close(self) -> None:
        """Close the session, waiting at most :data:`CLOSE_SECONDS`; safe to call twice or after
        the connection dropped."""
        session, self._session, self._motion = self._session, None, None
        if session is not None:
            close_within(session, CLOSE_SECONDS)

    def __enter__(self) -> NaoBridge:
        return self if self._motion is not None else self.connect()

    def _call(self, method: str, *args, blocking: bool = False):
        if self._motion is None:
            raise RobotConnectionError(f"not connected to {self.url}: call connect() first")
        timeout = self.motion_timeout if blocking else self.timeout
        try:
            with signals_for_the_main_thread():  # libqi may start a thread for the call
                future = getattr(self._motion, method)(*args, _async=True)
            return future.value(self._ms(timeout))
        except RuntimeError as err:
            message = _first_line(err)
            if any(lost in message for lost in _CONNECTION_LOST) or not self._session.isConnected():
                raise RobotConnectionError(
                    f"lost the robot at {self.url} during ALMotion.{method} ({message}; "
                    f"waited at most {timeout:g} s)"
                ) from err
            raise DemoscrubError(
                f"the robot at {self.url} refused ALMotion.{method}: {message}"
            ) from err

    @staticmethod
    def _ms(seconds: float) -> int:
        return max(1, round(seconds * 1000))


def close_within(session, seconds: float) -> bool:
    """Close a qi ``session`` on a daemon thread and wait at most ``seconds`` for it; whether it
    closed in time. The wait releases the interpreter lock, which a libqi thread may need to
    finish, so closing from the main thread itself could wait forever."""
    closer = threading.Thread(target=session.close, name="qi-session-close", daemon=True)
    closer.start()
    closer.join(seconds)
    return not closer.is_alive()


def _wait(future, seconds: float, failure: Callable[[str], RobotConnectionError]):
    """The value of a qi ``future`` within ``seconds``, or ``failure(why)`` raised."""
    try:
        return future.value(NaoBridge._ms(seconds))
    except RuntimeError as err:
        why = _first_line(err)
        if "timeout" in why.lower():
            why = f"no answer within {round(seconds, 1):g} s"
        raise failure(why) from err


def _first_line(err: BaseException) -> str:
    return str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
