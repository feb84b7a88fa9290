"""The imitation loop, over the real qi protocol against the simulated Nao on loopback: what the
robot receives is inside its hardware limits, changes by at most max_delta per frame, goes to the
eight arm joints, and comes between a wake-up and a rest (also on Ctrl-C, SIGTERM and SIGHUP); a
lost robot stops the loop at once."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import click
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from conftest import NEEDS_QI

from demoscrub.cli.main import Terminated, take_termination_signals
from demoscrub.cli.record import record
from demoscrub.cli.robot import imitate_command, sim_nao_command
from demoscrub.errors import DemoscrubError
from demoscrub.nao.keypoints import ARM_JOINTS, STATE_NAMES, Keypoints
from demoscrub.nao.limits import HARDWARE_LIMITS, JOINT_NAMES, PAPER_LIMITS
from demoscrub.policies.io import TrainedPolicy, save_policy
from demoscrub.policies.limiting_filter import LimitingFilter
from demoscrub.policies.models import make_policy
from demoscrub.robot.bridge import NaoBridge, RobotConnectionError, require_qi
from demoscrub.robot.imitation import STOP_SIGNALS, imitate, plan_frame, robot_policy
from demoscrub.robot.sim import STAND_INIT, SimulatedMotion, SimulatedRobot, serve

ACTION_NAMES = [f"action.{name}" for name in JOINT_NAMES]
#: Performer facing the camera, arms out: pixel positions of the arm joints.
ARMS_OUT = {"LShoulder": (380, 200), "RShoulder": (260, 200), "LElbow": (450, 200),
            "RElbow": (190, 200), "LWrist": (520, 200), "RWrist": (120, 200)}
BODY_25 = {"RShoulder": 2, "RElbow": 3, "RWrist": 4, "LShoulder": 5, "LElbow": 6, "LWrist": 7}


def keypoints(joints=ARMS_OUT, confidence=0.9, label="frame") -> Keypoints:
    names = tuple(joints)
    return Keypoints(np.array([joints[n] for n in names], float), np.full(len(names), confidence),
                     names, source=label)


def wave(states: np.ndarray) -> np.ndarray:
    """A policy: both arms' shoulder pitch follows the left wrist's height, the rest stays put."""
    angles = np.tile(STAND_INIT, (len(states), 1))
    wrist_y = states[:, STATE_NAMES.index("state.LWrist_y")]
    angles[:, [0, 4]] = (wrist_y[:, None] - 200.0) / 100.0
    return np.clip(angles, PAPER_LIMITS[:, 0], PAPER_LIMITS[:, 1])


def wrist_heights(heights) -> list[tuple[str, Keypoints]]:
    return [(f"f{i}", keypoints({**ARMS_OUT, "LWrist": (520, y)}, label=f"f{i}"))
            for i, y in enumerate(heights)]


@pytest.fixture
def served():
    motion = SimulatedMotion(realtime=False)
    session, url = serve(port=0, motion=motion)
    yield motion, session, url
    session.close()


def sent_angles(motion: SimulatedMotion) -> np.ndarray:
    return np.array([e["values"] for e in motion.getCommandLog() if e["method"] == "setAngles"])


def test_robot_policy_puts_the_actions_in_joint_order():
    order = list(reversed(ACTION_NAMES))
    policy = robot_policy(lambda s: np.tile(np.arange(8.0)[::-1], (len(s), 1)), STATE_NAMES,
                          order, "p.pt")
    np.testing.assert_array_equal(policy(np.zeros((2, 12))), np.tile(np.arange(8.0), (2, 1)))


def test_robot_policy_refuses_a_policy_of_other_states_or_joints():
    with pytest.raises(DemoscrubError, match="p.pt: the policy reads states"):
        robot_policy(wave, ["state.a"] * 12, ACTION_NAMES, "p.pt")
    with pytest.raises(DemoscrubError, match="p.pt: the policy gives actions"):
        robot_policy(wave, STATE_NAMES, ACTION_NAMES[:7] + ["action.HeadYaw"], "p.pt")


def test_missing_joints_hold_the_pose_without_asking_the_policy():
    def never(states):
        raise AssertionError("the policy was asked without a full state")

    weak_wrist = keypoints({**ARMS_OUT}, label="f7")
    weak_wrist.confidence[ARM_JOINTS.index("LWrist")] = 0.1
    proposed, decision = plan_frame(weak_wrist, never, STAND_INIT, 0.3, min_confidence=0.3)
    assert proposed is None and not decision.send
    np.testing.assert_array_equal(decision.angles, STAND_INIT)
    assert decision.reasons == ("joints missing or below confidence 0.3: LWrist (0.10)",)


def test_a_non_finite_policy_output_is_held_and_a_wrong_shape_is_an_error():
    proposed, decision = plan_frame(keypoints(), lambda s: np.full((1, 8), np.nan), STAND_INIT, 0.3)
    assert np.isnan(proposed).all() and not decision.send
    with pytest.raises(DemoscrubError, match=r"shape \(1, 7\)"):
        plan_frame(keypoints(), lambda s: np.zeros((1, 7)), STAND_INIT, 0.3)


@NEEDS_QI
def test_over_qi_the_robot_receives_safe_commands_between_wake_up_and_rest(served):
    motion, _, url = served
    frames = wrist_heights([200, 50, 400, 400, 400])
    frames[1][1].confidence[ARM_JOINTS.index("RElbow")] = 0.0
    stiffness_during_run = []
    with NaoBridge(url, timeout=2.0) as robot:
        result = imitate(frames, wave, robot, fraction_max_speed=0.3, max_delta=0.3,
                         on_frame=lambda _: stiffness_during_run.append(robot.get_stiffnesses(
                             JOINT_NAMES)))
    assert np.all(np.array(stiffness_during_run) == 1.0) and len(stiffness_during_run) == 5
    log = motion.getCommandLog()
    assert [e["method"] for e in log] == ["wakeUp"] + ["setAngles"] * 4 + ["rest"]
    commands = [e for e in log if e["method"] == "setAngles"]
    assert all(e["names"] == list(JOINT_NAMES) and e["fraction"] == 0.3 for e in commands)
    sent = sent_angles(motion)
    assert np.all((sent >= HARDWARE_LIMITS[:, 0]) & (sent <= HARDWARE_LIMITS[:, 1]))
    steps = np.diff(np.vstack([STAND_INIT, sent]), axis=0)
    assert np.max(np.abs(steps)) <= 0.3 + 1e-12
    # The wrist at 200 px asks for pitch 0, at 400 px for 2.0: 0.3 rad steps from stand-init,
    # with no step for the frame whose right elbow was missing.
    np.testing.assert_allclose(sent[:, 0], STAND_INIT[0] + np.array([-0.3, 0.0, 0.3, 0.6]))
    assert (result.frames, result.commands, result.interrupted) == (5, 4, False)
    assert motion.getStiffnesses("Body") == [0.0] * 8 and not motion.robotIsWakeUp()


@NEEDS_QI
def test_dropping_the_connection_mid_run_stops_the_loop_with_a_clear_error(served):
    motion, session, url = served

    def frames():
        for i, frame in enumerate(wrist_heights([200] * 50)):
            if i == 3:
                session.close()
            yield frame

    start = time.monotonic()
    with NaoBridge(url, timeout=2.0) as robot, pytest.raises(RobotConnectionError, match="lost"):
        imitate(frames(), wave, robot)
    assert time.monotonic() - start < 1.5
    assert [e["method"] for e in motion.getCommandLog()] == ["wakeUp"] + ["setAngles"] * 3


def test_ctrl_c_ends_the_run_and_the_robot_rests():
    robot = SimulatedRobot(SimulatedMotion(realtime=False))

    def frames():
        yield from wrist_heights([200, 210])
        raise KeyboardInterrupt

    result = imitate(frames(), wave, robot)
    assert result.interrupted and result.frames == 2
    assert robot.motion.getCommandLog()[-1]["method"] == "rest"


@pytest.fixture
def termination_signals():
    """SIGTERM and SIGHUP raise Terminated in this process, as the command line makes them."""
    previous = {signum: signal.getsignal(signum) for signum in (signal.SIGTERM, signal.SIGHUP)}
    take_termination_signals()
    yield
    for signum, handler in previous.items():
        signal.signal(signum, handler)


class SignalledRobot(SimulatedRobot):
    """The in-process simulated Nao; ``signum`` reaches this process once, as ``method`` begins
    (``before``) or right after it returns."""

    def __init__(self, method: str, signum: int, before: bool):
        super().__init__(SimulatedMotion(realtime=False))
        self.method, self.signum, self.before = method, signum, before

    def _call(self, method, *args, blocking=False):
        signalled = method == self.method
        if signalled:
            self.method = None
        if signalled and self.before:
            signal.raise_signal(self.signum)
        result = super()._call(method, *args, blocking=blocking)
        if signalled and not self.before:
            signal.raise_signal(self.signum)
        return result


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_just_after_wake_up_still_rests_the_robot(termination_signals, signum):
    robot = SignalledRobot("wakeUp", signum, before=False)
    result = imitate(wrist_heights([200, 210]), wave, robot)
    assert isinstance(result.interruption, Terminated) and result.interruption.signum == signum
    assert result.interrupted and (result.frames, result.commands) == (0, 0)
    assert [e["method"] for e in robot.motion.getCommandLog()] == ["wakeUp", "rest"]
    assert not robot.motion.robotIsWakeUp()


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_while_the_robot_rests_waits_until_it_has_rested(termination_signals, signum):
    handlers = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    robot = SignalledRobot("rest", signum, before=True)
    with pytest.raises(Terminated) as caught:
        imitate(wrist_heights([200, 210]), wave, robot)
    assert caught.value.signum == signum
    assert robot.motion.getCommandLog()[-1]["method"] == "rest"
    assert robot.motion.getStiffnesses("Body") == [0.0] * 8
    assert {s: signal.getsignal(s) for s in STOP_SIGNALS} == handlers


def test_a_policy_error_still_rests_the_robot():
    robot = SimulatedRobot(SimulatedMotion(realtime=False))
    with pytest.raises(DemoscrubError, match="shape"):
        imitate(wrist_heights([200]), lambda s: np.zeros((1, 3)), robot)
    assert [e["method"] for e in robot.motion.getCommandLog()] == ["wakeUp", "rest"]


def test_settling_reaches_a_still_images_pose_in_capped_steps():
    robot = SimulatedRobot(SimulatedMotion(realtime=True))
    result = imitate(wrist_heights([0]), wave, robot, fraction_max_speed=1.0, max_delta=0.3,
                     settle_seconds=5.0)
    # The wrist at the top of the image asks for both shoulder pitches at -2.0 (arms up).
    goal = STAND_INIT.copy()
    goal[[0, 4]] = -2.0
    np.testing.assert_allclose(result.final_pose, goal, atol=0.02)
    sent = sent_angles(robot.motion)
    assert len(sent) == int(np.ceil((STAND_INIT[0] + 2.0) / 0.3))
    assert np.max(np.abs(np.diff(np.vstack([STAND_INIT, sent]), axis=0))) <= 0.3 + 1e-12


@NEEDS_QI
def test_loop_rate_over_qi(served):
    _, _, url = served
    frames = wrist_heights(np.linspace(150, 250, 300))
    with NaoBridge(url, timeout=2.0) as robot:
        result = imitate(frames, wave, robot)
    print(f"imitation loop over qi: {result.frames_per_second:.0f} frames per second")
    assert result.commands == 300 and result.frames_per_second > 50


def write_openpose(folder, frames) -> None:
    """OpenPose BODY_25 files as ``--write_json`` writes them; a joint not given is 0, 0, 0."""
    folder.mkdir()
    for i, joints in enumerate(frames):
        flat = [0.0] * 75
        for name, (x, y) in joints.items():
            flat[3 * BODY_25[name] : 3 * BODY_25[name] + 3] = [float(x), float(y), 0.9]
        people = [{"person_id": [-1], "pose_keypoints_2d": flat, "face_keypoints_2d": [],
                   "hand_left_keypoints_2d": [], "hand_right_keypoints_2d": []}]
        (folder / f"clip_{i:012d}_keypoints.json").write_text(
            json.dumps({"version": 1.3, "people": people}))


def write_policy(path, pose) -> None:
    """A linear policy file that asks for ``pose`` whatever it sees, with the paper's filter."""
    module = make_policy("linear", 12, 8)
    with torch.no_grad():
        module.core.weight.zero_()
        module.core.bias.copy_(torch.as_tensor(pose, dtype=torch.float64))
    limits = LimitingFilter(PAPER_LIMITS[:, 0], PAPER_LIMITS[:, 1], list(ACTION_NAMES))
    save_policy(TrainedPolicy(module, list(STATE_NAMES), list(ACTION_NAMES), limits), path)


@NEEDS_QI
def test_the_command_drives_a_served_sim_from_openpose_files(served, tmp_path):
    motion, _, url = served
    no_wrist = {name: xy for name, xy in ARMS_OUT.items() if name != "LWrist"}
    write_openpose(tmp_path / "clip", [ARMS_OUT, no_wrist, ARMS_OUT])
    pose = np.array([0.5, 1.6, 0.0, -0.2, 0.5, -1.6, 0.0, 0.2])
    write_policy(tmp_path / "policy.pt", pose)
    result = CliRunner().invoke(imitate_command, [
        "--policy", str(tmp_path / "policy.pt"), str(tmp_path / "clip"), "--robot", url,
        "--max-delta", "2.0", "--settle", "0", "--render", str(tmp_path / "out.png"), "--quiet",
    ])
    assert result.exit_code == 0, result.output
    assert "3 frames, 2 commands sent (2 adjusted by the safety layer), 1 held" in result.output
    assert "held clip_000000000001: " in result.output and "LWrist (0.00)" in result.output
    assert "frames per second" in result.output
    sent = sent_angles(motion)
    np.testing.assert_allclose(sent[-1], np.clip(pose, *HARDWARE_LIMITS.T))
    assert (tmp_path / "out.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert motion.getCommandLog()[-1]["method"] == "rest"


def test_the_command_on_the_in_process_sim_writes_an_animation(tmp_path):
    write_openpose(tmp_path / "clip", [ARMS_OUT, ARMS_OUT])
    write_policy(tmp_path / "policy.pt", STAND_INIT)
    result = CliRunner().invoke(imitate_command, [
        "--policy", str(tmp_path / "policy.pt"), str(tmp_path / "clip"), "--robot", "sim",
        "--settle", "0", "--render", str(tmp_path / "run.gif"), "--quiet",
    ])
    assert result.exit_code == 0, result.output
    from PIL import Image

    with Image.open(tmp_path / "run.gif") as gif:
        assert gif.n_frames == 2


@NEEDS_QI
def test_the_command_reports_an_unreachable_robot(tmp_path):
    write_openpose(tmp_path / "clip", [ARMS_OUT])
    write_policy(tmp_path / "policy.pt", STAND_INIT)
    session, url = serve(port=0, motion=SimulatedMotion(realtime=False))
    session.close()
    result = CliRunner().invoke(imitate_command, [
        "--policy", str(tmp_path / "policy.pt"), str(tmp_path / "clip"), "--robot", url,
    ])
    assert isinstance(result.exception, RobotConnectionError)
    assert f"cannot reach a Nao at {url}" in str(result.exception)


def test_the_command_refuses_a_render_format_before_touching_the_robot(tmp_path):
    write_policy(tmp_path / "policy.pt", STAND_INIT)
    result = CliRunner().invoke(imitate_command, [
        "--policy", str(tmp_path / "policy.pt"), "x", "--robot", "tcp://127.0.0.1:1",
        "--render", "out.jpg",
    ])
    assert isinstance(result.exception, DemoscrubError)
    assert "expected one of .png, .gif" in str(result.exception)
    assert not isinstance(result.exception, RobotConnectionError)


@pytest.mark.parametrize(
    ("option", "value"), [("--speed", "0"), ("--speed", "1.5"), ("--max-delta", "0"),
                          ("--min-confidence", "1.1"), ("--settle", "-1"), ("--timeout", "0")],
)
def test_out_of_range_options_are_usage_errors(tmp_path, option, value):
    write_policy(tmp_path / "policy.pt", STAND_INIT)
    result = CliRunner().invoke(imitate_command, [
        "--policy", str(tmp_path / "policy.pt"), "x", "--robot", "tcp://127.0.0.1:1", option, value,
    ])
    assert result.exit_code == 2 and f"Invalid value for '{option}'" in result.output


def _float_options():
    for command in (imitate_command, sim_nao_command, record):
        for param in command.params:
            if isinstance(param.type, click.types.FloatParamType):
                yield command, param.opts[0]


FLOAT_OPTIONS = list(_float_options())


def test_the_float_options_below_include_every_known_one():
    assert {(command.name, option) for command, option in FLOAT_OPTIONS} >= {
        ("imitate", "--speed"), ("imitate", "--max-delta"), ("imitate", "--min-confidence"),
        ("imitate", "--settle"), ("imitate", "--timeout"), ("sim-nao", "--render-every"),
        ("record", "--min-confidence"),
    }


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
@pytest.mark.parametrize(("command", "option"), FLOAT_OPTIONS,
                         ids=[f"{c.name} {o}" for c, o in FLOAT_OPTIONS])
def test_every_float_option_refuses_nan_and_infinity(tmp_path, command, option, value):
    write_policy(tmp_path / "policy.pt", STAND_INIT)
    required = {
        "imitate": ["--policy", str(tmp_path / "policy.pt"), "x", "--robot", "tcp://127.0.0.1:1"],
        "sim-nao": ["--port", "0"],
        "record": ["x", "--angles", "a.csv", "--out", str(tmp_path / "out.csv")],
    }[command.name]
    result = CliRunner().invoke(command, [*required, option, value])
    assert result.exit_code == 2, result.output
    assert f"Invalid value for '{option}': {value!r} is not a finite number" in result.output
    assert not (tmp_path / "out.csv").exists()


def test_a_non_finite_number_holds_an_openpose_frame_only_where_the_policy_reads_it(tmp_path):
    clip = tmp_path / "clip"
    write_openpose(clip, [ARMS_OUT] * 4)
    files = sorted(clip.iterdir())

    def put(path, index, value, spelling=None):
        document = json.loads(path.read_text())
        document["people"][0]["pose_keypoints_2d"][index] = value
        text = json.dumps(document)
        path.write_text(text if spelling is None else text.replace(*spelling))

    # The right knee (BODY_25 10) as OpenPose's C++ writer spells NaN; no arm joint needs it.
    put(files[1], 3 * 10, math.nan, ("NaN", "nan"))
    # The left wrist's (7) confidence: the state needs it.
    put(files[2], 3 * 7 + 2, math.nan)
    # The neck's (1) x, infinite as C++ writes it: parsed, but not part of the state.
    put(files[3], 3 * 1, -math.inf, ("-Infinity", "-inf"))
    write_policy(tmp_path / "policy.pt", STAND_INIT)
    result = CliRunner().invoke(imitate_command, [
        "--policy", str(tmp_path / "policy.pt"), str(clip), "--robot", "sim", "--settle", "0",
        "--quiet",
    ])
    assert result.exit_code == 0, result.output
    assert "4 frames, 3 commands sent (0 adjusted by the safety layer), 1 held" in result.output
    held = [line for line in result.output.splitlines() if line.startswith("held ")]
    assert held == [
        "held clip_000000000002: joints missing or below confidence 0.3: LWrist (not finite)"
    ]


@NEEDS_QI
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_rest_the_robot_and_exit_128_plus_the_signal(served, tmp_path, signum):
    motion, _, url = served
    clip = tmp_path / "clip"
    write_openpose(clip, [ARMS_OUT] * 3)
    # A fourth frame that never comes, like a stalled camera's: the run waits for it mid-way.
    stalled = clip / "clip_000000000003_keypoints.json"
    os.mkfifo(stalled)
    write_policy(tmp_path / "policy.pt", np.array([0.5, 0.3, 0.0, -0.5, 0.5, -0.3, 0.0, 0.5]))
    run = subprocess.Popen(
        [sys.executable, "-m", "demoscrub", "imitate", "--policy", str(tmp_path / "policy.pt"),
         str(clip), "--robot", url, "--settle", "0", "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    camera = None
    try:
        # The run opens the stalled frame only once the third is sent and counted; the open
        # write end then keeps its read waiting (a signal on the robot's reply would race).
        deadline = time.monotonic() + 60.0
        while camera is None and run.poll() is None and time.monotonic() < deadline:
            try:
                camera = os.open(stalled, os.O_WRONLY | os.O_NONBLOCK)
            except OSError:
                time.sleep(0.02)
        assert camera is not None and motion.robotIsWakeUp() and run.poll() is None
        # Our open returned as the run's open of the frame did; let the run get into its read.
        # A signal between its open and its read is only seen at the next frame: CPython looks
        # for signals around a blocking read only when the read is interrupted (2 of 10 runs
        # without this pause hung, every other thread of the run blocking the signal).
        time.sleep(0.5)
        signalled = time.monotonic()
        run.send_signal(signum)
        while motion.robotIsWakeUp() and time.monotonic() < signalled + 30.0:
            time.sleep(0.005)
        rested = time.monotonic() - signalled
        # Once rested the run closes its libqi session, which on a loaded machine was seen to
        # take over 20 s (cli/robot.py, sim-nao's watchdog): the exit gets longer than that.
        out, err = run.communicate(timeout=90.0)
        exited = time.monotonic() - signalled
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
        if camera is not None:
            os.close(camera)
    print(f"{signal.Signals(signum).name}: rested {rested:.3f} s, exited {exited:.2f} s after it")
    assert run.returncode == 128 + signum
    assert err.splitlines() == [
        f"demoscrub: stopped by {signal.Signals(signum).name}; the robot rested"
    ]
    assert "3 frames, 3 commands sent" in out
    assert [e["method"] for e in motion.getCommandLog()] == ["wakeUp"] + ["setAngles"] * 3 + [
        "rest"]
    client = require_qi().Session()
    try:
        client.connect(url)
        almotion = client.service("ALMotion")
        assert almotion.robotIsWakeUp() is False
        assert almotion.getStiffnesses("Body") == [0.0] * 8
    finally:
        client.close()


@pytest.fixture(scope="module")
def astronaut_photo(tmp_path_factory):
    pytest.importorskip("mediapipe", reason="MediaPipe not installed (demoscrub[pose])")
    data = pytest.importorskip("skimage.data", reason="scikit-image not installed")
    import cv2

    path = tmp_path_factory.mktemp("photo") / "astronaut.png"
    cv2.imwrite(str(path), cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR))
    return path


@NEEDS_QI
def test_the_command_imitates_a_real_photo_over_qi(served, tmp_path, astronaut_photo):
    motion, _, url = served
    pose = np.array([-1.0, 0.3, 0.0, -0.5, -1.0, -0.3, 0.0, 0.5])
    write_policy(tmp_path / "policy.pt", pose)
    args = ["--policy", str(tmp_path / "policy.pt"), str(astronaut_photo), "--robot", url,
            "--settle", "0", "--quiet"]
    # Her left wrist is hidden behind the helmet she holds: MediaPipe gives it 0.13.
    held = CliRunner().invoke(imitate_command, args)
    assert held.exit_code == 0, held.output
    assert "held astronaut: joints missing or below confidence 0.3: LWrist (0.13)" in held.output
    assert len(sent_angles(motion)) == 0
    sent = CliRunner().invoke(imitate_command, args + ["--min-confidence", "0.1"])
    assert sent.exit_code == 0, sent.output
    np.testing.assert_allclose(sent_angles(motion), [STAND_INIT + np.clip(
        pose - STAND_INIT, -0.3, 0.3)])
    methods = [e["method"] for e in motion.getCommandLog()]
    assert methods == ["wakeUp", "rest", "wakeUp", "setAngles", "rest"]
