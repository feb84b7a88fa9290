"""Fig. 8 style pictures: the Nao's arms are drawn where forward kinematics puts them, the
performer's unconfident joints are left out, and files are complete PNGs and GIFs."""

import numpy as np
import pytest
from matplotlib.figure import Figure
from PIL import Image

from demoscrub.nao.keypoints import Keypoints
from demoscrub.nao.kinematics import forward_kinematics
from demoscrub.robot.render import draw_nao, draw_performer, posture_figure, write_gif, write_png
from demoscrub.robot.sim import CROUCH, STAND_INIT

ARMS_UP = np.array([-1.5, 0.2, 0.0, -0.3, -1.5, -0.2, 0.0, 0.3])
NAMES = ("LShoulder", "RShoulder", "LElbow", "RElbow", "LWrist", "RWrist")
XY = np.array([[380, 200], [260, 200], [450, 200], [190, 200], [520, 150], [120, 250]], float)


def axes():
    return Figure().subplots()


def arm_lines(ax):
    """The drawn arms: lines of three points (shoulder, elbow, wrist)."""
    return [np.column_stack(line.get_data()) for line in ax.lines if len(line.get_xdata()) == 3]


@pytest.mark.parametrize(("view", "horizontal"), [("front", 1), ("side", 0)])
def test_the_arms_are_drawn_at_their_forward_kinematics(view, horizontal):
    ax = axes()
    draw_nao(ax, ARMS_UP, view)
    points = forward_kinematics(ARMS_UP)
    left, right = arm_lines(ax)
    np.testing.assert_allclose(left, points[0:3][:, [horizontal, 2]])
    np.testing.assert_allclose(right, points[3:6][:, [horizontal, 2]])


def test_in_the_front_view_the_robots_left_arm_is_on_the_right():
    ax = axes()
    draw_nao(ax, STAND_INIT, "front")
    left, right = arm_lines(ax)
    assert left[:, 0].min() > 0 > right[:, 0].max()


def test_an_unknown_view_is_refused():
    with pytest.raises(ValueError, match="view"):
        draw_nao(axes(), STAND_INIT, "top")


def test_the_performer_is_drawn_in_image_coordinates_without_unconfident_joints():
    ax = axes()
    confidence = np.array([1.0, 1.0, 1.0, 1.0, 0.1, 1.0])
    draw_performer(ax, XY, NAMES, confidence, min_confidence=0.3, image_size=(640, 480))
    markers = {tuple(np.ravel(line.get_data())) for line in ax.lines if line.get_marker() == "o"}
    assert markers == {tuple(p) for i, p in enumerate(XY) if i != 4}
    bones = [line for line in ax.lines if line.get_marker() != "o"]
    # Shoulder line and four arm bones, less the left forearm that ends in the unseen wrist.
    assert len(bones) == 4
    assert ax.get_ylim() == (480, 0)


def test_posture_figure_has_a_panel_per_view():
    keypoints = Keypoints(XY, np.ones(6), NAMES)
    assert len(posture_figure(STAND_INIT, keypoints).axes) == 3
    assert len(posture_figure(STAND_INIT, side_view=False).axes) == 1


def test_write_png_writes_a_whole_png_and_leaves_no_temporary_file(tmp_path):
    target = tmp_path / "pose.png"
    write_png(target, CROUCH, Keypoints(XY, np.ones(6), NAMES, image_size=(640, 480)))
    with Image.open(target) as image:
        assert image.format == "PNG" and image.size[0] > image.size[1]
    assert [p.name for p in tmp_path.iterdir()] == ["pose.png"]


def test_write_gif_has_one_frame_per_step(tmp_path):
    keypoints = Keypoints(XY, np.ones(6), NAMES)
    frames = [("a", keypoints, STAND_INIT), ("b", None, ARMS_UP), ("c", keypoints, CROUCH)]
    write_gif(tmp_path / "run.gif", frames, fps=5)
    with Image.open(tmp_path / "run.gif") as gif:
        assert gif.format == "GIF" and gif.n_frames == 3


def test_an_animation_needs_frames(tmp_path):
    with pytest.raises(ValueError, match="at least one frame"):
        write_gif(tmp_path / "run.gif", [])
