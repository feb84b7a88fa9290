"""The simulated Nao: joints move toward their commands at fractionMaxSpeed times their speed
limits, stay still without stiffness, are clamped to the hardware limits; every call is logged."""

import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import NEEDS_QI

from demoscrub.errors import DemoscrubError
from demoscrub.nao.limits import HARDWARE_LIMITS, JOINT_NAMES, VELOCITY_LIMITS
from demoscrub.robot.bridge import NaoBridge, require_qi
from demoscrub.robot.sim import (
    CROUCH,
    POSTURE_SPEED,
    STAND_INIT,
    SimulatedMotion,
    SimulatedRobot,
    advance,
    posture_changes,
    serve,
    time_to_reach,
)

NAMES = list(JOINT_NAMES)


def awake_motion() -> SimulatedMotion:
    motion = SimulatedMotion(realtime=False)
    motion.wakeUp()
    return motion


def test_advance_moves_at_most_speed_times_dt_and_stops_at_the_command():
    measured = np.zeros(3)
    commanded = np.array([1.0, -1.0, 0.05])
    moved = advance(measured, commanded, np.full(3, 2.0), np.ones(3), dt=0.1)
    np.testing.assert_allclose(moved, [0.2, -0.2, 0.05])


def test_advance_leaves_joints_without_stiffness_where_they_are():
    moved = advance(np.zeros(2), np.ones(2), np.full(2, 5.0), np.array([0.0, 0.3]), dt=1.0)
    np.testing.assert_array_equal(moved, [0.0, 1.0])


def test_time_to_reach_is_the_slowest_stiff_joints_distance_over_its_speed():
    seconds = time_to_reach(
        np.zeros(3), np.array([1.0, 3.0, 10.0]), np.array([2.0, 2.0, 0.1]), np.array([1, 1, 0])
    )
    assert seconds == pytest.approx(1.5)
    assert time_to_reach(np.ones(2), np.ones(2), np.ones(2), np.ones(2)) == 0.0


def test_the_sim_starts_crouched_without_stiffness_and_wakes_up_into_stand_init():
    motion = SimulatedMotion(realtime=False)
    np.testing.assert_allclose(motion.getAngles(NAMES, True), CROUCH)
    assert motion.getStiffnesses(NAMES) == [0.0] * 8 and not motion.robotIsWakeUp()
    motion.wakeUp()
    np.testing.assert_allclose(motion.getAngles(NAMES, True), STAND_INIT)
    assert motion.getStiffnesses(NAMES) == [1.0] * 8 and motion.robotIsWakeUp()
    motion.rest()
    np.testing.assert_allclose(motion.getAngles(NAMES, True), CROUCH)
    assert motion.getStiffnesses("Body") == [0.0] * 8


def test_postures_are_inside_the_hardware_limits():
    for posture in (STAND_INIT, CROUCH):
        assert np.all((posture >= HARDWARE_LIMITS[:, 0]) & (posture <= HARDWARE_LIMITS[:, 1]))


def test_measured_angles_follow_set_angles_at_the_fraction_of_the_speed_limits():
    motion = awake_motion()
    target = np.zeros(8) + HARDWARE_LIMITS.mean(axis=1)
    motion.setAngles(NAMES, target.tolist(), 0.1)
    np.testing.assert_allclose(motion.getAngles(NAMES, False), target)
    motion.step(0.05)
    reach = 0.1 * VELOCITY_LIMITS * 0.05
    expected = STAND_INIT + np.clip(target - STAND_INIT, -reach, reach)
    np.testing.assert_allclose(motion.getAngles(NAMES, True), expected)
    motion.step(10.0)
    np.testing.assert_allclose(motion.getAngles(NAMES, True), target)


def test_a_new_set_angles_replaces_the_target_of_its_joints_only():
    motion = awake_motion()
    motion.setAngles(NAMES, [0.0] * 8, 0.5)
    motion.setAngles("LShoulderPitch", 1.0, 0.5)
    commanded = motion.getAngles(NAMES, False)
    assert commanded[0] == 1.0
    np.testing.assert_allclose(commanded[1:], np.clip(0.0, *HARDWARE_LIMITS[1:].T))


def test_commands_beyond_the_hardware_limits_are_clamped_but_logged_as_received():
    motion = awake_motion()
    motion.setAngles(NAMES, [3.0] * 8, 0.2)
    np.testing.assert_allclose(motion.getAngles(NAMES, False), HARDWARE_LIMITS[:, 1])
    entry = motion.getCommandLog()[-1]
    assert entry["method"] == "setAngles" and entry["names"] == NAMES
    assert entry["values"] == [3.0] * 8 and entry["fraction"] == 0.2


def test_joints_without_stiffness_do_not_move():
    motion = awake_motion()
    motion.setStiffnesses(["LShoulderPitch"], [0.0])
    motion.setAngles(NAMES, [0.0] * 8, 1.0)
    motion.step(5.0)
    measured = motion.getAngles(NAMES, True)
    assert measured[0] == pytest.approx(STAND_INIT[0])
    assert measured[4] == pytest.approx(0.0)


def test_angle_interpolation_blocks_until_the_joints_are_there():
    motion = awake_motion()
    motion.angleInterpolationWithSpeed(["RElbowRoll", "RElbowYaw"], [1.2, 0.0], 0.3)
    measured = motion.getAngles(["RElbowRoll", "RElbowYaw"], True)
    assert measured == [1.2, 0.0]


def test_real_time_wake_up_takes_the_time_the_speed_limits_impose():
    motion = SimulatedMotion(realtime=True)
    expected = np.max(np.abs(STAND_INIT - CROUCH) / (POSTURE_SPEED * VELOCITY_LIMITS))
    start = time.monotonic()
    motion.wakeUp()
    assert time.monotonic() - start >= expected
    np.testing.assert_allclose(motion.getAngles(NAMES, True), STAND_INIT)


def test_real_time_joints_move_with_the_wall_clock():
    motion = SimulatedMotion(realtime=True)
    motion.wakeUp()
    motion.setAngles(["LShoulderPitch"], [-2.0], 0.05)
    start = motion.getAngles(["LShoulderPitch"], True)[0]
    time.sleep(0.1)
    moved = start - motion.getAngles(["LShoulderPitch"], True)[0]
    speed = 0.05 * VELOCITY_LIMITS[0]
    assert 0.1 * speed <= moved <= 0.5 * speed


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda m: m.setAngles(["LKneePitch"], [0.0], 0.2), "unknown joints"),
        (lambda m: m.setAngles(NAMES, [0.0] * 7, 0.2), "8 joints need 8 angles"),
        (lambda m: m.setAngles(NAMES, [float("nan")] * 8, 0.2), "must be finite"),
        (lambda m: m.setAngles(NAMES, [0.0] * 8, 0.0), "fractionMaxSpeed"),
        (lambda m: m.setStiffnesses(["Foo"], 1.0), "unknown joints"),
    ],
)
def test_malformed_calls_are_refused_like_the_real_service(call, message):
    with pytest.raises(ValueError, match=message):
        call(SimulatedMotion(realtime=False))


def test_the_log_lists_every_call_in_order_and_keeps_the_newest():
    motion = SimulatedMotion(realtime=False, log_size=3)
    motion.wakeUp()
    motion.setStiffnesses("Body", 0.5)
    motion.setAngles(NAMES, [0.0] * 8, 0.2)
    motion.rest()
    log = motion.getCommandLog()
    assert [entry["method"] for entry in log] == ["setStiffnesses", "setAngles", "rest"]
    assert log[0]["names"] == ["Body"] and log[0]["values"] == [0.5] * 8
    assert log[0]["time"] <= log[1]["time"] <= log[2]["time"]


def test_the_in_process_robot_speaks_the_bridge_interface():
    robot = SimulatedRobot(SimulatedMotion(realtime=False))
    robot.wake_up()
    robot.set_angles(JOINT_NAMES, np.zeros(8), 1.0)
    robot.motion.step(1.0)
    np.testing.assert_allclose(robot.get_angles(JOINT_NAMES), np.clip(0.0, *HARDWARE_LIMITS.T))
    robot.rest()
    np.testing.assert_array_equal(robot.get_stiffnesses(JOINT_NAMES), np.zeros(8))


def test_posture_changes_yields_the_first_posture_and_then_each_move():
    motion = awake_motion()
    changes = posture_changes(motion, period=0.0)
    first = next(changes)
    motion.setAngles(NAMES, [0.0] * 8, 1.0)
    motion.step(0.01)
    second = next(changes)
    motion.step(0.01)
    third = next(changes)
    np.testing.assert_allclose(first[1], STAND_INIT)
    assert first[0] < second[0] < third[0]
    assert not np.allclose(second[1], third[1])


def test_posture_changes_stays_silent_while_the_robot_is_still():
    motion = awake_motion()
    changes = posture_changes(motion, period=0.005)
    next(changes)
    found = []
    waiting = threading.Thread(target=lambda: found.append(next(changes)))
    waiting.start()
    waiting.join(0.1)
    assert found == [] and waiting.is_alive()
    motion.setAngles(["LShoulderPitch"], [0.0], 1.0)
    motion.step(0.01)
    waiting.join(5.0)
    assert found[0][1][0] == pytest.approx(STAND_INIT[0] - 0.01 * VELOCITY_LIMITS[0])


@NEEDS_QI
def test_served_over_qi_the_service_exports_the_naoqi_methods_only():
    qi = require_qi()
    session, url = serve(port=0, motion=SimulatedMotion(realtime=False))
    client = qi.Session()
    try:
        client.connect(url)
        motion = client.service("ALMotion")
        exported = {name for name in dir(motion) if not name.startswith("_")}
        assert exported - {"async", "call", "isValid", "metaObject"} == {
            "setAngles", "angleInterpolationWithSpeed", "getAngles", "setStiffnesses",
            "getStiffnesses", "wakeUp", "rest", "robotIsWakeUp", "step", "getCommandLog",
        }
        motion.wakeUp()
        motion.setAngles(NAMES, [0.1] * 8, 0.3)
        assert [entry["method"] for entry in motion.getCommandLog()] == ["wakeUp", "setAngles"]
    finally:
        client.close()
        session.close()


@NEEDS_QI
def test_serving_on_a_port_in_use_is_a_clear_error():
    session, url = serve(port=0, motion=SimulatedMotion(realtime=False))
    try:
        with pytest.raises(DemoscrubError, match="cannot serve the simulated Nao.*in use"):
            serve(port=int(url.rsplit(":", 1)[1]))
    finally:
        session.close()


@NEEDS_QI
def test_sim_nao_serves_until_ctrl_c_and_keeps_pictures_of_the_posture(tmp_path):
    command = "from demoscrub.cli.robot import sim_nao_command; sim_nao_command()"
    server = subprocess.Popen(
        [sys.executable, "-c", command, "--port", "0", "--render-dir", str(tmp_path),
         "--render-every", "0.05"],
        stderr=subprocess.PIPE, text=True,
    )
    try:
        banner = server.stderr.readline()
        url = re.search(r"serving ALMotion at (\S+);", banner)[1]
        picture = tmp_path / "posture.png"
        with NaoBridge(url, timeout=5.0) as robot:
            robot.wake_up()
            deadline = time.monotonic() + 20.0
            while not picture.exists() and time.monotonic() < deadline:
                time.sleep(0.05)
            first = picture.stat().st_mtime_ns
            robot.set_angles(JOINT_NAMES, np.zeros(8), 1.0)
            while picture.stat().st_mtime_ns == first and time.monotonic() < deadline:
                time.sleep(0.05)
            assert picture.stat().st_mtime_ns != first
            # The crouch it started in, then at least one posture on the way to the command.
            assert len(list(tmp_path.glob("posture_*.png"))) >= 2
            np.testing.assert_allclose(robot.get_angles(JOINT_NAMES, use_sensors=False),
                                       np.clip(0.0, *HARDWARE_LIMITS.T))
        server.send_signal(signal.SIGINT)
        assert server.wait(timeout=20.0) == 0
        assert "simulated Nao stopped" in server.stderr.read()
    finally:
        server.kill()
        server.wait()


@NEEDS_QI
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_sim_nao_stops_cleanly_on_sigterm_and_sighup(signum):
    server = subprocess.Popen(
        [sys.executable, "-m", "demoscrub", "sim-nao", "--port", "0"],
        stderr=subprocess.PIPE, text=True,
    )
    try:
        url = re.search(r"serving ALMotion at (\S+);", server.stderr.readline())[1]
        with NaoBridge(url, timeout=5.0) as robot:
            robot.wake_up()
        signalled = time.monotonic()
        server.send_signal(signum)
        assert server.wait(timeout=20.0) == 128 + signum
        print(f"sim-nao: exited {time.monotonic() - signalled:.2f} s after "
              f"{signal.Signals(signum).name}")
        assert server.stderr.read().splitlines() == [
            f"simulated Nao stopped by {signal.Signals(signum).name}"
        ]
    finally:
        server.kill()
        server.wait()
