"""A simulated Nao: an ALMotion service backed by a kinematic model of the two arms.

The model keeps what real ALMotion keeps for each arm joint: the commanded angle (clamped to the
hardware limits, as the robot does), the measured angle (moving toward the command at
``fractionMaxSpeed`` times the joint's speed limit, and not at all at stiffness 0) and the
stiffness. Time advances with the wall clock (``realtime``) or only by explicit :meth:`step`
calls, which makes tests deterministic. Served over qi with :func:`serve`, it answers the same
calls a real Nao does, so the bridge and the imitation loop talk to it unchanged; it also logs what
it received (``getCommandLog``) so a test can check it.

Only the eight arm joints of :data:`JOINT_NAMES` exist here; ``"Body"`` names all of them.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Iterator, Sequence

import numpy as np

from demoscrub.errors import DemoscrubError
from demoscrub.nao.limits import HARDWARE_LIMITS, JOINT_NAMES, VELOCITY_LIMITS, clip_to
from demoscrub.robot.bridge import Robot, require_qi, signals_for_the_main_thread


def _mirror(left: Sequence[float]) -> np.ndarray:
    """Both arms from the left arm's angles in degrees: the right arm's rolls and yaw flip sign."""
    pitch, roll, yaw, elbow_roll = left
    return np.deg2rad([pitch, roll, yaw, elbow_roll, pitch, -roll, -yaw, -elbow_roll])


#: Arm angles close to NAOqi's ``StandInit`` posture (arms down, elbows a little bent), which
#: ``wakeUp`` ends in.
STAND_INIT = _mirror([80.0, 10.0, -70.0, -35.0])
#: Arm angles close to NAOqi's ``Crouch`` posture (hands near the knees), which ``rest`` ends in.
CROUCH = _mirror([85.0, 5.0, -70.0, -60.0])
#: Fraction of the maximum speed the sim's ``wakeUp`` and ``rest`` move at.
POSTURE_SPEED = 0.5


def advance(
    measured: np.ndarray, commanded: np.ndarray, speed: np.ndarray, stiffness: np.ndarray, dt: float
) -> np.ndarray:
    """Measured angles after ``dt`` seconds of moving toward ``commanded`` at ``speed`` rad/s.

    Joints at stiffness 0 have no torque and stay where they are.
    """
    reach = np.clip(commanded - measured, -speed * dt, speed * dt)
    return np.where(stiffness > 0, measured + reach, measured)


def time_to_reach(
    measured: np.ndarray, commanded: np.ndarray, speed: np.ndarray, stiffness: np.ndarray
) -> float:
    """Seconds until every stiff joint reaches its command (0 when they all have)."""
    moving = (stiffness > 0) & (commanded != measured)
    if not moving.any():
        return 0.0
    return float(np.max(np.abs(commanded - measured)[moving] / speed[moving]))


class KinematicNao:
    """The state of the simulated arms and its clock; not thread-safe (the service locks it).

    Parameters
    ----------
    posture : ndarray [8]
        Initial measured and commanded angles (the crouch a switched-off Nao sits in).
    realtime : bool
        Advance with the wall clock on every :meth:`catch_up`; otherwise only :meth:`advance` moves.
    """

    def __init__(self, posture: np.ndarray = CROUCH, realtime: bool = True):
        self.commanded = clip_to(posture, HARDWARE_LIMITS)
        self.measured = self.commanded.copy()
        self.stiffness = np.zeros(len(JOINT_NAMES))
        self.speed = VELOCITY_LIMITS * POSTURE_SPEED
        self.realtime = realtime
        self.time = 0.0
        self._wall = time.monotonic()

    def catch_up(self) -> None:
        """Advance by the wall time since the last catch-up, when running in real time."""
        if self.realtime:
            now = time.monotonic()
            self.advance(now - self._wall)
            self._wall = now

    def advance(self, dt: float) -> None:
        """Move the measured angles ``dt`` seconds on."""
        self.measured = advance(self.measured, self.commanded, self.speed, self.stiffness, dt)
        self.time += dt

    def command(self, joints: np.ndarray, angles: np.ndarray, fraction_max_speed: float) -> None:
        """Set new targets for ``joints`` (indices), clamped to the hardware limits."""
        target = self.commanded.copy()
        target[joints] = angles
        self.commanded = clip_to(target, HARDWARE_LIMITS)
        self.speed[joints] = VELOCITY_LIMITS[joints] * fraction_max_speed

    def finish_motion(self) -> None:
        """Run until the stiff joints reach their commands: sleeping in real time, else at once."""
        remaining = time_to_reach(self.measured, self.commanded, self.speed, self.stiffness)
        if self.realtime:
            time.sleep(remaining)
            self.catch_up()
        else:
            self.advance(remaining)
        # Floating-point steps may stop a hair short; the motion is over by definition.
        self.measured = np.where(self.stiffness > 0, self.commanded, self.measured)


def _joint_indices(names: str | Sequence[str]) -> np.ndarray:
    if isinstance(names, str):
        names = list(JOINT_NAMES) if names == "Body" else [names]
    unknown = [n for n in names if n not in JOINT_NAMES]
    if unknown:
        raise ValueError(f"unknown joints {unknown}; the simulated Nao has {list(JOINT_NAMES)}")
    return np.array([JOINT_NAMES.index(n) for n in names], dtype=int)


def _joint_values(values: float | Sequence[float], count: int, what: str) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    if array.ndim == 0:
        array = np.full(count, float(array))
    if array.shape != (count,):
        raise ValueError(f"{count} joints need {count} {what}, got {array.size}")
    if not np.isfinite(array).all():
        raise ValueError(f"{what} must be finite, got {array.tolist()}")
    return array


def _record(motion: SimulatedMotion, method: str, names, values: np.ndarray, fraction: float):
    # A module function, not a method: qi would export a method to clients.
    motion.received.append({
        "method": method,
        "names": [names] if isinstance(names, str) else list(names),
        "values": values.tolist(),
        "fraction": fraction,
        "time": motion.nao.time,
    })


def _check_fraction(fraction: float) -> float:
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fractionMaxSpeed must be in (0, 1], got {fraction}")
    return float(fraction)


class SimulatedMotion:
    """The ALMotion service of the simulated Nao, with the real service's (camelCase) names.

    Parameters
    ----------
    realtime : bool
        Let time pass with the wall clock; with False only :meth:`step` moves the joints and
        blocking calls finish at once.
    log_size : int
        How many received calls :meth:`getCommandLog` keeps (the oldest are dropped).
    """

    def __init__(self, realtime: bool = True, log_size: int = 10_000):
        self.nao = KinematicNao(realtime=realtime)
        self.lock = threading.Lock()
        self.received: collections.deque[dict] = collections.deque(maxlen=log_size)

    def setAngles(self, names, angles, fractionMaxSpeed):
        """Set joint targets and return at once; a later call replaces the targets."""
        with self.lock:
            self.nao.catch_up()
            joints = _joint_indices(names)
            targets = _joint_values(angles, len(joints), "angles")
            fraction = _check_fraction(fractionMaxSpeed)
            _record(self, "setAngles", names, targets, fraction)
            self.nao.command(joints, targets, fraction)

    def angleInterpolationWithSpeed(self, names, targetAngles, maxSpeedFraction):
        """Move joints to targets and return when they are there."""
        with self.lock:
            self.nao.catch_up()
            joints = _joint_indices(names)
            targets = _joint_values(targetAngles, len(joints), "angles")
            fraction = _check_fraction(maxSpeedFraction)
            _record(self, "angleInterpolationWithSpeed", names, targets, fraction)
            self.nao.command(joints, targets, fraction)
            self.nao.finish_motion()

    def getAngles(self, names, useSensors):
        """Measured (``useSensors``) or commanded angles of ``names``."""
        with self.lock:
            self.nao.catch_up()
            angles = self.nao.measured if useSensors else self.nao.commanded
            return angles[_joint_indices(names)].tolist()

    def setStiffnesses(self, names, stiffnesses):
        """Set stiffness, 0 (free, the joint does not move) to 1 (full torque)."""
        with self.lock:
            self.nao.catch_up()
            joints = _joint_indices(names)
            values = np.clip(_joint_values(stiffnesses, len(joints), "stiffnesses"), 0.0, 1.0)
            _record(self, "setStiffnesses", names, values, 0.0)
            self.nao.stiffness[joints] = values

    def getStiffnesses(self, names):
        """Stiffness of ``names``."""
        with self.lock:
            return self.nao.stiffness[_joint_indices(names)].tolist()

    def wakeUp(self):
        """Stiffness on, then move to the standing posture; returns when there."""
        with self.lock:
            self.nao.catch_up()
            _record(self, "wakeUp", [], np.empty(0), POSTURE_SPEED)
            self.nao.stiffness = np.ones(len(JOINT_NAMES))
            self.nao.command(np.arange(len(JOINT_NAMES)), STAND_INIT, POSTURE_SPEED)
            self.nao.finish_motion()

    def rest(self):
        """Move to the crouching posture, then stiffness off; returns when done."""
        with self.lock:
            self.nao.catch_up()
            _record(self, "rest", [], np.empty(0), POSTURE_SPEED)
            self.nao.command(np.arange(len(JOINT_NAMES)), CROUCH, POSTURE_SPEED)
            self.nao.finish_motion()
            self.nao.stiffness = np.zeros(len(JOINT_NAMES))

    def robotIsWakeUp(self):
        """Whether any joint is stiff."""
        with self.lock:
            return bool((self.nao.stiffness > 0).any())

    def step(self, seconds):
        """Let ``seconds`` of simulated time pass (on top of the wall clock in real time)."""
        with self.lock:
            self.nao.catch_up()
            self.nao.advance(float(seconds))

    def getCommandLog(self):
        """What the service received, oldest first: one dict per call with ``method``, ``names``,
        ``values`` (angles or stiffnesses as sent, before clamping), ``fraction`` (speed) and
        ``time`` (simulated seconds)."""
        with self.lock:
            return [dict(entry) for entry in self.received]


class SimulatedRobot(Robot):
    """The bridge's interface to a :class:`SimulatedMotion` in this process, without qi."""

    def __init__(self, motion: SimulatedMotion | None = None):
        self.url = "sim"
        self.motion = SimulatedMotion() if motion is None else motion

    def _call(self, method: str, *args, blocking: bool = False):
        return getattr(self.motion, method)(*args)

    def close(self) -> None:
        """Nothing to release: the simulated Nao lives as long as this object."""


def posture_changes(
    motion: SimulatedMotion, period: float, tolerance: float = 1e-4
) -> Iterator[tuple[float, np.ndarray]]:
    """Every ``period`` seconds, ``(simulated time, measured angles [8])`` if the posture moved
    by more than ``tolerance`` (rad) since the last one yielded; the first check always yields."""
    last = None
    while True:
        with motion.lock:
            motion.nao.catch_up()
            seconds, pose = motion.nao.time, motion.nao.measured.copy()
        if last is None or np.max(np.abs(pose - last)) > tolerance:
            last = pose
            yield seconds, pose
        time.sleep(period)


def serve(port: int = 9559, host: str = "127.0.0.1", motion: SimulatedMotion | None = None):
    """Serve a simulated Nao's ALMotion over qi, as NAOqi does on a robot.

    Parameters
    ----------
    port : int
        TCP port; 0 picks a free one (read it from the returned URL).
    motion : SimulatedMotion, optional
        The service to register; a new real-time one by default.

    Returns
    -------
    session : qi.Session
        The listening session; ``session.close()`` stops serving.
    url : str
        The endpoint clients connect to, e.g. ``tcp://127.0.0.1:9559``.
    """
    qi = require_qi()
    with signals_for_the_main_thread():
        session = qi.Session()
    try:
        with signals_for_the_main_thread():
            session.listenStandalone(f"tcp://{host}:{port}")
    except RuntimeError as err:
        session.close()
        # libqi's message ends with the socket error, followed by a source location in brackets.
        detail = str(err).strip().splitlines()[-1].split(" [")[0]
        raise DemoscrubError(f"cannot serve the simulated Nao on {host}:{port}: {detail}") from err
    session.registerService("ALMotion", SimulatedMotion() if motion is None else motion)
    return session, session.endpoints()[0]
