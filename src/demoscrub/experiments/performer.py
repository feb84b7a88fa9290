"""A human performer facing a camera: body proportions, 3D arm joints, projection, keypoint noise.

Conventions. The performer's frame is the Nao torso frame moved to the middle of the shoulders
(mm; x forward towards the camera, y to the performer's left, z up). The performer shows the pose
whose Nao angles are the action: every limb points where the Nao's would, with the performer's own
lengths (the robot imitates anatomically: its left arm copies the performer's left arm). The
camera looks back at the performer, so the performer's left arm appears on the image's right, as
for any person facing a camera, and the keypoint names keep the performer's own sides (as OpenPose
names them). Pixels: x to the right, y down, in a 640 x 480 image.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from demoscrub.nao.keypoints import ARM_JOINTS, OTHER_SIDE
from demoscrub.nao.kinematics import KEYPOINT_NAMES, forward_kinematics

IMAGE_WIDTH, IMAGE_HEIGHT = 640, 480

#: State keypoints in the column order of the state (x then y of each); OTHER_SIDE and
#: swap_sides (demoscrub.nao.keypoints) index them.
STATE_KEYPOINTS: tuple[str, ...] = ARM_JOINTS
STATE_NAMES: tuple[str, ...] = tuple(f"state.{k}_{axis}" for k in STATE_KEYPOINTS for axis in "xy")
#: Keypoints a pose detector may snap onto the other arm's twin: the elbows and wrists.
SNAP_KEYPOINTS: tuple[int, ...] = tuple(
    STATE_KEYPOINTS.index(k) for k in ("LElbow", "RElbow", "LWrist", "RWrist")
)
_STATE_ROWS = [KEYPOINT_NAMES.index(k) for k in STATE_KEYPOINTS]

# Adult proportions (mm) of joint centres: half the distance between the shoulder joints, shoulder
# to elbow, elbow to wrist. An overall size factor couples them; each also varies on its own.
HALF_SHOULDER_WIDTH = 180.0
UPPER_ARM = 300.0
FOREARM = 250.0
SIZE_SPREAD = 0.06
PROPORTION_SPREAD = 0.04

# Pixel noise of the keypoint detector per keypoint kind (shoulder, elbow, wrist), and its rare
# larger misplacements (a limb confused with the background or the other arm).
KEYPOINT_NOISE_PX = {"Shoulder": 2.0, "Elbow": 2.5, "Wrist": 3.0}
JITTER_PROBABILITY = 0.03
JITTER_PX = 12.0


def _take(obj, rows: np.ndarray):
    return type(obj)(**{f.name: getattr(obj, f.name)[rows] for f in fields(obj)})


@dataclass(frozen=True)
class Body:
    """Arm proportions of performers, each field ``[n]`` (mm)."""

    half_shoulder_width: np.ndarray
    upper_arm: np.ndarray
    forearm: np.ndarray

    def take(self, rows: np.ndarray) -> Body:
        """The bodies at ``rows`` (e.g. one per demonstration from one per performer)."""
        return _take(self, rows)


def sample_bodies(n: int, rng: np.random.Generator) -> Body:
    """``n`` adult bodies: shoulders about 360 mm apart, upper arm 300 mm, forearm 250 mm."""
    size = 1.0 + SIZE_SPREAD * rng.standard_normal(n)

    def part(length: float) -> np.ndarray:
        return length * size * (1.0 + PROPORTION_SPREAD * rng.standard_normal(n))

    return Body(part(HALF_SHOULDER_WIDTH), part(UPPER_ARM), part(FOREARM))


def _unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def arm_keypoints(angles: np.ndarray, body: Body) -> np.ndarray:
    """3D shoulders, elbows and wrists ``[n, 6, 3]`` (rows of KEYPOINT_NAMES) of performers showing
    the Nao poses ``angles`` ``[n, 8]``: the Nao's limb directions with the performers' lengths."""
    nao = forward_kinematics(angles)
    points = np.empty_like(nao)
    for side, rows in ((1.0, slice(0, 3)), (-1.0, slice(3, 6))):
        shoulder, elbow, wrist = np.moveaxis(nao[:, rows], 1, 0)
        upper = _unit(elbow - shoulder)
        lower = _unit(wrist - elbow)
        human_shoulder = np.zeros_like(shoulder)
        human_shoulder[:, 1] = side * body.half_shoulder_width
        human_elbow = human_shoulder + body.upper_arm[:, None] * upper
        human_wrist = human_elbow + body.forearm[:, None] * lower
        points[:, rows] = np.stack([human_shoulder, human_elbow, human_wrist], axis=1)
    return points


@dataclass(frozen=True)
class Camera:
    """Pinhole cameras, each field with a leading ``[n]``.

    ``rotation`` rows are the image's x (right), y (down) and viewing directions in the performer's
    frame; ``position`` is the optical centre (mm); ``focal`` and ``principal`` are in pixels.
    """

    position: np.ndarray
    rotation: np.ndarray
    focal: np.ndarray
    principal: np.ndarray

    def take(self, rows: np.ndarray) -> Camera:
        """The cameras at ``rows``."""
        return _take(self, rows)


# Camera placement (mm, rad): a webcam or phone on a tripod 2.2-3.4 m in front of the performer,
# aimed near the shoulders, the performer turned a little from it, the camera a little below or
# above shoulder height and slightly tilted; 55-65 degree horizontal field of view.
DISTANCE_MM = (2200.0, 3400.0)
AIM_OFFSET_MM = {"mean": (0.0, -50.0), "std": (40.0, 60.0)}
TURN_STD, TURN_MAX = 0.12, 0.3
ELEVATION_MEAN, ELEVATION_STD = -0.03, 0.06
ROLL_STD = 0.03
FOCAL_PX = (500.0, 620.0)
PRINCIPAL_STD_PX = 6.0


def sample_cameras(n: int, rng: np.random.Generator) -> Camera:
    """``n`` cameras facing the performer with the variation described by the module constants."""
    aim = np.zeros((n, 3))
    aim[:, 1:] = rng.normal(AIM_OFFSET_MM["mean"], AIM_OFFSET_MM["std"], size=(n, 2))
    distance = rng.uniform(*DISTANCE_MM, size=n)
    turn = np.clip(rng.normal(0.0, TURN_STD, size=n), -TURN_MAX, TURN_MAX)
    elevation = rng.normal(ELEVATION_MEAN, ELEVATION_STD, size=n)
    roll = rng.normal(0.0, ROLL_STD, size=n)
    towards_camera = np.stack(
        [np.cos(elevation) * np.cos(turn), np.cos(elevation) * np.sin(turn), np.sin(elevation)],
        axis=1,
    )
    position = aim + distance[:, None] * towards_camera
    view = -towards_camera
    right = np.cross(view, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(view, right)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    rotation = np.stack([c * right + s * down, c * down - s * right, view], axis=1)
    focal = rng.uniform(*FOCAL_PX, size=n)
    principal = rng.normal([IMAGE_WIDTH / 2, IMAGE_HEIGHT / 2], PRINCIPAL_STD_PX, size=(n, 2))
    return Camera(position, rotation, focal, principal)


def project(points: np.ndarray, camera: Camera) -> np.ndarray:
    """Pixels ``[n, k, 2]`` of points ``[n, k, 3]`` (performer frame, mm) seen by ``camera``."""
    in_camera = np.einsum("nij,nkj->nki", camera.rotation, points - camera.position[:, None])
    return (camera.focal[:, None, None] * in_camera[..., :2] / in_camera[..., 2:]
            + camera.principal[:, None])


def keypoint_noise(pixels: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Detector noise on state-ordered keypoints ``[n, 6, 2]``: a few pixels, now and then more."""
    sigma = np.array([KEYPOINT_NOISE_PX[k[1:]] for k in STATE_KEYPOINTS])
    noise = rng.standard_normal(pixels.shape) * sigma[:, None]
    jitter = rng.random(pixels.shape[:2]) < JITTER_PROBABILITY
    noise += jitter[..., None] * rng.normal(0.0, JITTER_PX, size=pixels.shape)
    return pixels + noise


def observe(angles: np.ndarray, body: Body, camera: Camera, rng: np.random.Generator) -> np.ndarray:
    """States ``[n, 12]`` (columns :data:`STATE_NAMES`, pixels): the detected keypoints of each
    performer showing ``angles`` ``[n, 8]`` to its camera."""
    pixels = project(arm_keypoints(angles, body)[:, _STATE_ROWS], camera)
    return keypoint_noise(pixels, rng).reshape(len(angles), -1)


def snap_keypoints(
    states: np.ndarray, keypoint: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """States ``[n, 12]`` in which keypoint ``keypoint[i]`` (an index into STATE_KEYPOINTS) of row
    ``i`` is detected on its twin of the other arm, with the detector's noise of that keypoint."""
    points = np.array(states, dtype=float).reshape(len(states), -1, 2)
    keypoint = np.asarray(keypoint)
    rows = np.arange(len(points))
    sigma = np.array([KEYPOINT_NOISE_PX[k[1:]] for k in STATE_KEYPOINTS])[keypoint]
    twin = np.asarray(OTHER_SIDE)[keypoint]
    noise = sigma[:, None] * rng.standard_normal((len(rows), 2))
    points[rows, keypoint] = points[rows, twin] + noise
    return points.reshape(len(points), -1)
