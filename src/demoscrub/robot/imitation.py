"""The imitation loop: frames -> key joints -> policy (and its limiting filter) -> safety -> robot.

:func:`plan_frame` is the decision for one frame, free of I/O; :func:`imitate` runs it frame by
frame against a :class:`~demoscrub.robot.bridge.Robot` and handles the robot's stiffness: wake up
before the first frame, rest after the last one, on Ctrl-C (and the SIGTERM and SIGHUP the command
line raises like it) and on errors, except when the connection itself is gone (there is nothing
left to rest then).
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from demoscrub.errors import DemoscrubError
from demoscrub.nao.keypoints import STATE_NAMES, Keypoints, MissingJointsError, to_state
from demoscrub.nao.limits import HARDWARE_LIMITS, JOINT_NAMES, clip_to
from demoscrub.robot.bridge import STOP_SIGNALS, Robot, RobotConnectionError
from demoscrub.robot.safety import SafetyDecision, check_max_delta, check_speed, hold, make_safe

#: States [N, 12] in STATE_NAMES order -> joint angles [N, 8] in JOINT_NAMES order.
Policy = Callable[[np.ndarray], np.ndarray]

#: How close (rad) the measured pose must come to a command for the settling phase to go on.
SETTLE_TOLERANCE = 0.02
#: Seconds between checks of the measured pose while settling.
SETTLE_PERIOD = 0.02
#: Signals that stop a run; while the robot rests they wait until it has.


@dataclass(frozen=True)
class FrameOutcome:
    """One frame of the loop: its label, its key joints, what the policy proposed (None when it
    was not asked) and what the safety layer did with it."""

    label: str
    keypoints: Keypoints
    proposed: np.ndarray | None
    decision: SafetyDecision


@dataclass(frozen=True)
class ImitationResult:
    """What a run did.

    Attributes
    ----------
    frames, commands : int
        Frames processed and commands sent for them (a held frame sends none).
    seconds : float
        Wall time of the frame loop, pose estimation included, wake-up, settling and rest not.
    interruption : KeyboardInterrupt or None
        What ended the run early: Ctrl-C, or a SIGTERM or SIGHUP raised like it (the robot still
        rested); None when the frames ran out.
    final_pose : ndarray [8]
        The robot's measured arm angles just before it rested.
    last_keypoints : Keypoints or None
        The key joints of the last frame.
    """

    frames: int
    commands: int
    seconds: float
    interruption: KeyboardInterrupt | None
    final_pose: np.ndarray
    last_keypoints: Keypoints | None

    @property
    def interrupted(self) -> bool:
        """Whether Ctrl-C or a signal raised like it ended the run."""
        return self.interruption is not None

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("nan")


def robot_policy(
    predict: Policy, state_names: Sequence[str], action_names: Sequence[str], source: str
) -> Policy:
    """``predict`` as a :data:`Policy` of the loop: states in :data:`STATE_NAMES` order in, angles
    in :data:`JOINT_NAMES` order out, whatever order the policy's actions were trained in.

    ``action_names`` may carry the demonstration set's ``action.`` prefix. A policy trained on
    other states or actions cannot drive the robot: that is a user error naming ``source``.
    """
    if tuple(state_names) != STATE_NAMES:
        raise DemoscrubError(
            f"{source}: the policy reads states {list(state_names)}, but the imitation loop gives "
            f"{list(STATE_NAMES)} (pixel positions of the arm joints)"
        )
    joints = [name.removeprefix("action.") for name in action_names]
    if sorted(joints) != sorted(JOINT_NAMES):
        raise DemoscrubError(
            f"{source}: the policy gives actions {list(action_names)}; driving the Nao needs "
            f"exactly the joints {list(JOINT_NAMES)}"
        )
    order = [joints.index(name) for name in JOINT_NAMES]
    return lambda states: np.asarray(predict(states))[:, order]


def plan_frame(
    keypoints: Keypoints,
    policy: Policy,
    last_safe: np.ndarray,
    max_delta: float,
    min_confidence: float = 0.3,
) -> tuple[np.ndarray | None, SafetyDecision]:
    """The policy's proposal for one frame and the safety layer's decision about it.

    Missing or unconfident joints hold ``last_safe`` without asking the policy; a policy output of
    the wrong shape is a user error (the wrong policy file).
    """
    try:
        state = to_state(keypoints, min_confidence)
    except MissingJointsError as err:
        # The frame's label travels beside the decision; the reason need not repeat it.
        return None, hold(last_safe, str(err).removeprefix(f"{keypoints.source}: "))
    proposed = np.asarray(policy(state[None, :]), dtype=float)
    if proposed.shape != (1, len(JOINT_NAMES)):
        raise DemoscrubError(
            f"the policy gave an output of shape {proposed.shape} for one state; the robot needs "
            f"{len(JOINT_NAMES)} joint angles ({', '.join(JOINT_NAMES)})"
        )
    return proposed[0], make_safe(proposed[0], last_safe, max_delta)


def settle(
    robot: Robot,
    proposed: np.ndarray,
    last_safe: np.ndarray,
    fraction_max_speed: float,
    max_delta: float,
    seconds: float,
) -> np.ndarray:
    """Keep stepping toward ``proposed`` for up to ``seconds`` until the robot is there.

    A still image gives a single frame, whose change the safety cap would cut to ``max_delta``;
    this sends further capped steps, each once the robot has reached the previous one. Returns the
    last pose commanded.
    """
    goal = clip_to(proposed, HARDWARE_LIMITS)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        measured = robot.get_angles(JOINT_NAMES, use_sensors=True)
        if np.max(np.abs(measured - last_safe)) <= SETTLE_TOLERANCE:
            if np.array_equal(last_safe, goal):
                break
            last_safe = make_safe(goal, last_safe, max_delta).angles
            robot.set_angles(JOINT_NAMES, last_safe, fraction_max_speed)
        time.sleep(SETTLE_PERIOD)
    return last_safe


def imitate(
    frames: Iterable[tuple[str, Keypoints]],
    policy: Policy,
    robot: Robot,
    fraction_max_speed: float = 0.2,
    max_delta: float = 0.3,
    min_confidence: float = 0.3,
    settle_seconds: float = 0.0,
    on_frame: Callable[[FrameOutcome], None] | None = None,
) -> ImitationResult:
    """Drive ``robot`` with ``policy`` frame by frame.

    Parameters
    ----------
    frames
        ``(label, keypoints)`` in order; a webcam's never ends, Ctrl-C stops it (the result then
        says so, and the robot rests as after the last frame).
    policy
        States [N, 12] -> angles [N, 8], its limiting filter applied.
    robot
        A connected :class:`~demoscrub.robot.bridge.Robot` (the bridge, or the simulated Nao).
    fraction_max_speed
        Speed of every command, a fraction of each joint's maximum speed.
    max_delta
        Largest change of any joint per frame (rad).
    min_confidence
        Joints below it count as missing: the frame holds the last safe pose.
    settle_seconds
        After the last frame, time allowed to reach its pose in capped steps (see :func:`settle`).
    on_frame
        Called with each frame's :class:`FrameOutcome`, e.g. to print why a frame was held.

    Raises
    ------
    RobotConnectionError
        The robot became unreachable; the loop stops at once.
    """
    fraction_max_speed = check_speed(fraction_max_speed)
    max_delta = check_max_delta(max_delta)
    count = commands = 0
    seconds = 0.0
    interruption, lost = None, False
    last_keypoints, last_proposed = None, None
    try:
        try:
            robot.wake_up()
            last_safe = robot.get_angles(JOINT_NAMES, use_sensors=True)
            start = time.perf_counter()
            try:
                for label, keypoints in frames:
                    proposed, decision = plan_frame(
                        keypoints, policy, last_safe, max_delta, min_confidence
                    )
                    if decision.send:
                        robot.set_angles(JOINT_NAMES, decision.angles, fraction_max_speed)
                        last_safe, last_proposed = decision.angles, proposed
                        commands += 1
                    count += 1
                    last_keypoints = keypoints
                    if on_frame is not None:
                        on_frame(FrameOutcome(label, keypoints, proposed, decision))
            finally:
                seconds = time.perf_counter() - start
            if last_proposed is not None and settle_seconds > 0:
                settle(robot, last_proposed, last_safe, fraction_max_speed, max_delta,
                       settle_seconds)
        except KeyboardInterrupt as stop:
            interruption = stop
        final_pose = robot.get_angles(JOINT_NAMES, use_sensors=True)
    except RobotConnectionError:
        lost = True
        raise
    finally:
        if not lost:
            with signals_held():
                robot.rest()
    return ImitationResult(count, commands, seconds, interruption, final_pose, last_keypoints)


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """Hold :data:`STOP_SIGNALS` until the block ends, then deliver the first one that came.

    Resting is what Ctrl-C, SIGTERM and SIGHUP are there to do: a second one must not cut it
    short. Only the main thread can hold them; elsewhere the block runs unguarded.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came: list[int] = []
    # A handler installed outside Python (getsignal gives None) could not be put back: left alone.
    held = [signum for signum in STOP_SIGNALS if signal.getsignal(signum) is not None]
    previous = {
        signum: signal.signal(signum, lambda signum, _frame: came.append(signum))
        for signum in held
    }
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        if came:
            signal.raise_signal(came[0])
