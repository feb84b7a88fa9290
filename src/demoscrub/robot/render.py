"""Pictures of imitation, in the manner of the paper's Fig. 8: the performer's key joints beside the
Nao's arms as forward kinematics places them.

The drawing functions take arrays and an axes; :func:`write_png` and :func:`write_gif` are the thin
file-writing shell. Both pictures are mirror images of the scene as a camera in front sees it: the
performer's left arm and the robot's left arm both appear on the right.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
from matplotlib.animation import FuncAnimation, PillowWriter
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from demoscrub.atomic import atomic_path
from demoscrub.nao.keypoints import Keypoints
from demoscrub.nao.kinematics import KEYPOINT_NAMES, forward_kinematics

LEFT_COLOUR, RIGHT_COLOUR, BODY_COLOUR = "tab:blue", "tab:red", "0.6"

#: Bones of the performer's stick figure and their colours; a bone is drawn when both ends are seen.
PERFORMER_BONES: tuple[tuple[str, str, str], ...] = (
    ("LShoulder", "LElbow", LEFT_COLOUR),
    ("LElbow", "LWrist", LEFT_COLOUR),
    ("RShoulder", "RElbow", RIGHT_COLOUR),
    ("RElbow", "RWrist", RIGHT_COLOUR),
    ("LShoulder", "RShoulder", BODY_COLOUR),
    ("LShoulder", "LHip", BODY_COLOUR),
    ("RShoulder", "RHip", BODY_COLOUR),
    ("LHip", "RHip", BODY_COLOUR),
)

#: Rows of each arm (shoulder, elbow, wrist) in the output of forward kinematics.
ARM_ROWS = {
    side: [KEYPOINT_NAMES.index(side + joint) for joint in ("Shoulder", "Elbow", "Wrist")]
    for side in "LR"
}

#: A sketch of the Nao's head and torso in the torso frame (mm) for orientation only: the neck
#: joint 126.5 mm above the torso origin, the hips 85 mm below it and 50 mm to each side.
HEAD_CENTRE_Z = 126.5 + 60.0
HEAD_RADIUS = 55.0
HIP_OFFSET_Y, HIP_OFFSET_Z = 50.0, -85.0
TORSO_HALF_DEPTH = 40.0

#: Fixed extents of the robot views so an animation does not jump (mm).
FRONT_LIMITS = ((-300.0, 300.0), (-200.0, 330.0))
SIDE_LIMITS = ((-250.0, 300.0), (-200.0, 330.0))


def _side_colour(name: str) -> str:
    return LEFT_COLOUR if name.startswith("L") else RIGHT_COLOUR


def draw_performer(
    ax,
    xy: np.ndarray,
    names: Sequence[str],
    confidence: np.ndarray | None = None,
    min_confidence: float = 0.3,
    image_size: tuple[int, int] | None = None,
) -> None:
    """The performer's stick figure in image coordinates (pixels, y down).

    Joints below ``min_confidence`` (or not finite) are left out, with the bones that need them,
    so a missing joint is visible as a gap rather than drawn at a guess.
    """
    xy = np.asarray(xy, dtype=float)
    names = list(names)
    confidence = np.ones(len(names)) if confidence is None else np.asarray(confidence)
    seen = {
        name: xy[i]
        for i, name in enumerate(names)
        if confidence[i] >= min_confidence and np.isfinite(xy[i]).all()
    }
    for a, b, colour in PERFORMER_BONES:
        if a in seen and b in seen:
            ax.plot(*np.transpose([seen[a], seen[b]]), color=colour, lw=3)
    for name, point in seen.items():
        ax.plot(*point, "o", color=_side_colour(name), ms=6)
    if image_size is not None:
        ax.set_xlim(0, image_size[0])
        ax.set_ylim(image_size[1], 0)
    else:
        ax.invert_yaxis()
    ax.set_aspect("equal")
    ax.set_title("performer")
    ax.set_xticks([])
    ax.set_yticks([])


def draw_nao(ax, angles: np.ndarray, view: str = "front") -> None:
    """The Nao's arms for joint angles ``[8]`` from forward kinematics, with a sketch of its body.

    ``view`` is ``"front"`` (facing the robot: its left on the right, axes y and z) or ``"side"``
    (from its right: forward to the right, axes x and z; the right arm is in front).
    """
    if view not in ("front", "side"):
        raise ValueError(f"view must be 'front' or 'side', got {view!r}")
    points = forward_kinematics(np.asarray(angles, dtype=float))
    horizontal, limits = (1, FRONT_LIMITS) if view == "front" else (0, SIDE_LIMITS)
    shoulder_z = points[ARM_ROWS["L"][0], 2]
    if view == "front":
        shoulder_y = points[ARM_ROWS["L"][0], 1]
        outline = [shoulder_y, -shoulder_y, -HIP_OFFSET_Y, HIP_OFFSET_Y]
    else:
        outline = [-TORSO_HALF_DEPTH, TORSO_HALF_DEPTH, TORSO_HALF_DEPTH, -TORSO_HALF_DEPTH]
    heights = [shoulder_z, shoulder_z, HIP_OFFSET_Z, HIP_OFFSET_Z]
    ax.fill(outline, heights, color=BODY_COLOUR, alpha=0.35, lw=0)
    ax.add_patch(Circle((0.0, HEAD_CENTRE_Z), HEAD_RADIUS, color=BODY_COLOUR, alpha=0.35))
    for side, colour in (("L", LEFT_COLOUR), ("R", RIGHT_COLOUR)):
        arm = points[ARM_ROWS[side]]
        ax.plot(arm[:, horizontal], arm[:, 2], "-o", color=colour, lw=4, ms=6)
    ax.set_xlim(*limits[0])
    ax.set_ylim(*limits[1])
    ax.set_aspect("equal")
    ax.set_title(f"Nao, {view}")
    ax.set_xticks([])
    ax.set_yticks([])


def posture_figure(
    angles: np.ndarray,
    keypoints: Keypoints | None = None,
    min_confidence: float = 0.3,
    side_view: bool = True,
    title: str | None = None,
) -> Figure:
    """A figure: the performer (when given), the Nao from the front and, optionally, the side."""
    panels = (keypoints is not None) + 1 + side_view
    fig = Figure(figsize=(3.6 * panels, 3.8))
    axes = fig.subplots(1, panels, squeeze=False)
    _draw_panels(axes[0], angles, keypoints, min_confidence, side_view)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def _draw_panels(axes, angles, keypoints, min_confidence, side_view) -> None:
    axes = list(axes)
    if keypoints is not None:
        draw_performer(
            axes.pop(0), keypoints.xy, keypoints.names, keypoints.confidence, min_confidence,
            keypoints.image_size,
        )
    draw_nao(axes.pop(0), angles, "front")
    if side_view:
        draw_nao(axes.pop(0), angles, "side")


def write_png(path: str | os.PathLike, angles: np.ndarray, keypoints: Keypoints | None = None,
              **options) -> None:
    """Write :func:`posture_figure` to a PNG file, atomically."""
    fig = posture_figure(angles, keypoints, **options)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=100)


def write_gif(
    path: str | os.PathLike,
    frames: Sequence[tuple[str, Keypoints | None, np.ndarray]],
    fps: float = 10.0,
    min_confidence: float = 0.3,
    side_view: bool = True,
) -> None:
    """Write an animation of ``(label, keypoints or None, angles [8])`` frames as a GIF, atomically.

    Every frame gets a performer panel, left empty when that frame had no keypoints.
    """
    if not frames:
        raise ValueError("an animation needs at least one frame")
    panels = 2 + side_view
    fig = Figure(figsize=(3.6 * panels, 3.8))
    axes = fig.subplots(1, panels, squeeze=False)[0]

    def draw(index: int):
        label, keypoints, angles = frames[index]
        for ax in axes:
            ax.clear()
        if keypoints is None:
            axes[0].set_title("performer (no keypoints)")
            axes[0].set_xticks([])
            axes[0].set_yticks([])
        _draw_panels(axes if keypoints is not None else axes[1:], angles, keypoints,
                     min_confidence, side_view)
        fig.suptitle(label)
        return list(axes)

    animation = FuncAnimation(fig, draw, frames=len(frames), blit=False)
    with atomic_path(path, suffix=".gif") as tmp:
        animation.save(tmp, writer=PillowWriter(fps=fps), dpi=80)
