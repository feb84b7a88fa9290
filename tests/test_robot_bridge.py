"""The NAOqi bridge over the real qi protocol, against the simulated Nao served on loopback:
plain floats on the wire, answers as arrays, and a RobotConnectionError (never a hang) when the
robot is unreachable, is not NAOqi, stops answering or goes away."""

import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import NEEDS_QI

from demoscrub.cli.main import cli
from demoscrub.errors import DemoscrubError
from demoscrub.nao.limits import HARDWARE_LIMITS, JOINT_NAMES
from demoscrub.robot import bridge
from demoscrub.robot.bridge import NaoBridge, RobotConnectionError, normalize_url, require_qi
from demoscrub.robot.sim import STAND_INIT, SimulatedMotion, serve


@pytest.fixture
def served():
    motion = SimulatedMotion(realtime=False)
    session, url = serve(port=0, motion=motion)
    yield motion, session, url
    session.close()


def free_port() -> int:
    session, url = serve(port=0, motion=SimulatedMotion(realtime=False))
    session.close()
    return int(url.rsplit(":", 1)[1])


@pytest.mark.parametrize(
    ("given", "expected"),
    [
        ("192.168.1.10", "tcp://192.168.1.10:9559"),
        ("nao.local:9600", "tcp://nao.local:9600"),
        ("tcp://127.0.0.1:9559", "tcp://127.0.0.1:9559"),
        ("tcps://nao.local", "tcps://nao.local:9559"),
    ],
)
def test_addresses_are_completed_to_qi_urls(given, expected):
    assert normalize_url(given) == expected


@pytest.mark.parametrize("given", ["", "http://nao.local:9559"])
def test_addresses_that_are_not_qi_urls_are_refused(given):
    with pytest.raises(DemoscrubError, match="robot"):
        normalize_url(given)


def test_missing_qi_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "qi", None)
    with pytest.raises(DemoscrubError, match=r"pip install 'demoscrub\[nao\]'"):
        NaoBridge("127.0.0.1").connect()


@NEEDS_QI
def test_numpy_angles_arrive_as_the_same_plain_floats(served):
    motion, _, url = served
    angles = np.linspace(-0.5, 0.5, 8, dtype=np.float32)
    with NaoBridge(url, timeout=2.0) as robot:
        robot.wake_up()
        robot.set_angles(JOINT_NAMES, angles, np.float64(0.25))
        commanded = robot.get_angles(JOINT_NAMES, use_sensors=False)
        measured = robot.get_angles(JOINT_NAMES)
    entry = motion.getCommandLog()[-1]
    assert entry["names"] == list(JOINT_NAMES) and entry["fraction"] == 0.25
    assert entry["values"] == [float(a) for a in angles]
    assert isinstance(commanded, np.ndarray) and commanded.shape == (8,)
    np.testing.assert_allclose(commanded, np.clip(angles, *HARDWARE_LIMITS.T), atol=1e-7)
    # Time stands still in the stepped sim: the arms are where wake-up left them.
    np.testing.assert_allclose(measured, STAND_INIT)


@NEEDS_QI
def test_stiffness_round_trips_and_wake_up_and_rest_switch_it(served):
    _, _, url = served
    with NaoBridge(url, timeout=2.0) as robot:
        np.testing.assert_array_equal(robot.get_stiffnesses(JOINT_NAMES), np.zeros(8))
        robot.wake_up()
        np.testing.assert_array_equal(robot.get_stiffnesses(JOINT_NAMES), np.ones(8))
        robot.set_stiffnesses(["LElbowRoll", "RElbowRoll"], [0.25, 0.5])
        np.testing.assert_array_equal(robot.get_stiffnesses(["LElbowRoll", "RElbowRoll"]),
                                      [0.25, 0.5])
        robot.rest()
        np.testing.assert_array_equal(robot.get_stiffnesses(JOINT_NAMES), np.zeros(8))


@NEEDS_QI
def test_a_refused_command_is_an_error_naming_the_call_not_a_lost_connection(served):
    _, _, url = served
    with NaoBridge(url, timeout=2.0) as robot:
        with pytest.raises(DemoscrubError, match="refused ALMotion.setAngles.*unknown") as err:
            robot.set_angles(["LKneePitch"], [0.0], 0.2)
        assert not isinstance(err.value, RobotConnectionError)


@NEEDS_QI
def test_an_unreachable_port_fails_fast_with_a_clear_error():
    url = f"tcp://127.0.0.1:{free_port()}"
    start = time.monotonic()
    with pytest.raises(RobotConnectionError, match=f"cannot reach a Nao at {url}"):
        NaoBridge(url, timeout=2.0).connect()
    assert time.monotonic() - start < 1.0


@pytest.fixture(params=["silent", "garbage", "hang-up"])
def not_naoqi(request):
    """A TCP server that accepts connections but is not NAOqi: it says nothing, answers with
    HTTP, or closes at once. Yields its URL."""
    server = socket.create_server(("127.0.0.1", 0))
    accepted = []

    def serve():
        while True:
            try:
                connection, _ = server.accept()
            except OSError:
                return
            accepted.append(connection)
            if request.param == "garbage":
                connection.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
            elif request.param == "hang-up":
                connection.close()

    threading.Thread(target=serve, daemon=True).start()
    yield f"tcp://127.0.0.1:{server.getsockname()[1]}"
    server.close()
    for connection in accepted:
        connection.close()


@NEEDS_QI
def test_a_server_that_is_not_naoqi_is_reported_within_seconds_whatever_the_timeout(not_naoqi):
    start = time.monotonic()
    with pytest.raises(RobotConnectionError) as caught:
        NaoBridge(not_naoqi, timeout=30.0).connect()
    seconds = time.monotonic() - start
    print(f"not NAOqi ({not_naoqi}): reported after {seconds:.2f} s")
    assert seconds < 3.0
    message = str(caught.value)
    assert message.startswith(f"{not_naoqi} accepts connections but does not answer like NAOqi")
    assert "\n" not in message


@NEEDS_QI
def test_imitate_reports_a_server_that_is_not_naoqi_in_one_line_within_seconds(
    not_naoqi, tmp_path
):
    from test_robot_imitation import ARMS_OUT, write_openpose, write_policy

    write_openpose(tmp_path / "clip", [ARMS_OUT])
    write_policy(tmp_path / "policy.pt", STAND_INIT)
    start = time.monotonic()
    result = CliRunner().invoke(cli, [
        "imitate", "--policy", str(tmp_path / "policy.pt"), str(tmp_path / "clip"),
        "--robot", not_naoqi, "--timeout", "30", "--quiet",
    ])
    seconds = time.monotonic() - start
    print(f"imitate --timeout 30, not NAOqi: exit {result.exit_code} after {seconds:.2f} s")
    assert seconds < 3.0 and result.exit_code == 2
    [line] = result.stderr.splitlines()
    assert line.startswith(
        f"demoscrub: error: {not_naoqi} accepts connections but does not answer like NAOqi (")


@NEEDS_QI
def test_a_naoqi_without_almotion_is_reported():
    qi = require_qi()
    session = qi.Session()
    session.listenStandalone("tcp://127.0.0.1:0")
    try:
        with pytest.raises(RobotConnectionError, match="Cannot find service 'ALMotion'"):
            NaoBridge(session.endpoints()[0], timeout=2.0).connect()
    finally:
        session.close()


@NEEDS_QI
def test_a_robot_that_goes_away_gives_a_connection_error_at_once(served):
    _, session, url = served
    robot = NaoBridge(url, timeout=2.0).connect()
    robot.wake_up()
    session.close()
    start = time.monotonic()
    with pytest.raises(RobotConnectionError, match=f"lost the robot at {url}"):
        robot.set_angles(JOINT_NAMES, np.zeros(8), 0.2)
    assert time.monotonic() - start < 1.0
    robot.close()
    robot.close()


class StalledMotion(SimulatedMotion):
    """An ALMotion whose setAngles does not return until released."""

    def __init__(self):
        super().__init__(realtime=False)
        self.release, self.returned = threading.Event(), threading.Event()

    def setAngles(self, names, angles, fractionMaxSpeed):
        self.release.wait(10.0)
        self.returned.set()


@NEEDS_QI
def test_a_robot_that_stops_answering_times_out_instead_of_hanging():
    motion = StalledMotion()
    session, url = serve(port=0, motion=motion)
    try:
        with NaoBridge(url, timeout=0.2) as robot:
            start = time.monotonic()
            with pytest.raises(RobotConnectionError, match="setAngles.*at most 0.2 s"):
                robot.set_angles(JOINT_NAMES, np.zeros(8), 0.2)
            assert time.monotonic() - start < 0.6
    finally:
        # A qi thread still inside Python when the interpreter exits aborts the process.
        motion.release.set()
        motion.returned.wait(10.0)
        session.close()


@NEEDS_QI
def test_calls_outside_a_connection_say_so(served):
    _, _, url = served
    robot = NaoBridge(url)
    with pytest.raises(RobotConnectionError, match="not connected"):
        robot.get_angles(JOINT_NAMES)
    with robot:
        robot.get_angles(JOINT_NAMES)
    with pytest.raises(RobotConnectionError, match="not connected"):
        robot.get_angles(JOINT_NAMES)


class StuckSession:
    """A qi session whose close waits until told to finish (libqi joining a busy thread)."""

    def __init__(self):
        self.release = threading.Event()
        self.closed = threading.Event()

    def close(self):
        self.release.wait()
        self.closed.set()


def test_a_session_close_that_hangs_is_given_up_after_close_seconds(monkeypatch):
    monkeypatch.setattr(bridge, "CLOSE_SECONDS", 0.3)
    robot = NaoBridge("tcp://127.0.0.1:9559")
    stuck = StuckSession()
    robot._session = stuck
    start = time.monotonic()
    robot.close()
    waited = time.monotonic() - start
    assert 0.25 < waited < 5.0 and not stuck.closed.is_set()
    robot.close()  # the bridge let go of the session: a second close does not wait again
    assert time.monotonic() - start < waited + 0.2
    stuck.release.set()
    assert stuck.closed.wait(5.0)


def test_a_session_that_closes_at_once_is_not_waited_for():
    stuck = StuckSession()
    stuck.release.set()
    start = time.monotonic()
    assert bridge.close_within(stuck, 30.0)
    assert time.monotonic() - start < 5.0 and stuck.closed.is_set()


@NEEDS_QI
@pytest.mark.parametrize(("argv", "status", "line"), [
    (["evaluate", "missing.pt", "missing.csv"], 2, "demoscrub: error:"),
    (["--version"], 0, "version"),
])
def test_the_program_keeps_its_exit_status_where_libqi_is_loaded(tmp_path, argv, status, line):
    # With qi imported the program leaves without the interpreter's shutdown: the exit status and
    # every line printed must survive that.
    script = ("import sys, qi\nfrom demoscrub.cli.main import main\n"
              f"sys.argv = ['demoscrub'] + {argv!r}\nmain()\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          cwd=tmp_path, timeout=120)
    assert done.returncode == status
    assert line in done.stdout + done.stderr
