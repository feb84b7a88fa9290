import shutil
from pathlib import Path

import numpy as np
import pytest

from demoscrub.errors import DemoscrubError
from demoscrub.nao.keypoints import Keypoints
from demoscrub.robot.perception.sources import (
    ImageFiles,
    OpenPoseFiles,
    VideoFile,
    Webcam,
    open_source,
    read_image,
)

BODY25 = Path(__file__).parent / "data" / "openpose" / "body25"

@pytest.fixture(scope="module")
def cv2():
    return pytest.importorskip("cv2", reason="OpenCV not installed (pip install 'demoscrub[pose]')")


def _solid(rgb, size=(6, 8)):
    return np.broadcast_to(np.array(rgb, dtype=np.uint8), (*size, 3)).copy()


def _write_rgb(cv2, path, image):
    assert cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))


def test_image_is_read_as_rgb_not_opencvs_bgr(cv2, tmp_path):
    _write_rgb(cv2, tmp_path / "red.png", _solid((255, 0, 0)))
    image = read_image(tmp_path / "red.png")
    assert image.dtype == np.uint8 and image.shape == (6, 8, 3)
    assert (image == [255, 0, 0]).all()


def test_grey_image_becomes_three_channels(cv2, tmp_path):
    assert cv2.imwrite(str(tmp_path / "g.png"), np.full((5, 5), 77, dtype=np.uint8))
    assert (read_image(tmp_path / "g.png") == 77).all()


def test_folder_gives_its_images_in_frame_order_and_ignores_other_files(cv2, tmp_path):
    for n in (10, 2, 1):
        _write_rgb(cv2, tmp_path / f"frame{n}.png", _solid((n, 0, 0)))
    (tmp_path / "notes.txt").write_text("not an image")
    source = open_source(tmp_path)
    assert isinstance(source, ImageFiles) and source.frame_count == 3
    frames = list(source)
    assert [label for label, _ in frames] == ["frame1", "frame2", "frame10"]
    assert [int(image[0, 0, 0]) for _, image in frames] == [1, 2, 10]
    assert not source.continuous and not source.gives_keypoints


def test_video_gives_every_frame_with_indexed_labels(cv2, tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 24))
    levels = [0, 60, 120, 180, 240]
    for level in levels:
        writer.write(np.full((24, 32, 3), level, dtype=np.uint8))
    writer.release()
    source = open_source(path)
    assert isinstance(source, VideoFile) and source.continuous and source.frame_count == 5
    frames = list(source)
    assert [label for label, _ in frames] == [f"clip_{i:06d}" for i in range(5)]
    assert all(image.shape == (24, 32, 3) and image.dtype == np.uint8 for _, image in frames)
    np.testing.assert_allclose([image.mean() for _, image in frames], levels, atol=3)


def test_file_that_is_not_a_video_is_refused(cv2, tmp_path):
    path = tmp_path / "broken.mp4"
    path.write_bytes(b"\x00" * 100)
    with pytest.raises(DemoscrubError, match=r"broken\.mp4: cannot be opened as a video"):
        open_source(path)


def test_unreadable_image_names_the_file(cv2, tmp_path):
    (tmp_path / "fake.jpg").write_text("not a JPEG")
    with pytest.raises(DemoscrubError, match=r"fake\.jpg: cannot be read as an image"):
        list(open_source(tmp_path / "fake.jpg"))


def test_absent_camera_is_reported(cv2):
    with pytest.raises(DemoscrubError, match="webcam 97: cannot be opened as a camera"):
        list(Webcam(97))


def test_webcam_spec_names_the_camera_index():
    source = open_source("webcam:3")
    assert isinstance(source, Webcam) and source.index == 3 and source.frame_count is None


def test_openpose_folder_gives_keypoints_even_beside_rendered_images(tmp_path):
    for path in BODY25.iterdir():
        shutil.copy(path, tmp_path)
    (tmp_path / "video_000000000000_rendered.png").write_bytes(b"")
    source = open_source(tmp_path)
    assert isinstance(source, OpenPoseFiles) and source.gives_keypoints
    frames = list(source)
    assert [label for label, _ in frames] == [f"video_00000000000{i}" for i in range(3)]
    assert all(isinstance(kp, Keypoints) and kp.source == label for label, kp in frames)


def test_single_openpose_file_is_one_frame():
    frames = list(open_source(BODY25 / "video_000000000000_keypoints.json"))
    assert len(frames) == 1 and frames[0][0] == "video_000000000000"


def test_missing_path_is_refused_with_what_was_expected(tmp_path):
    with pytest.raises(DemoscrubError, match=r"missing\.png: no such file or folder.*webcam:N"):
        open_source(tmp_path / "missing.png")


def test_unknown_file_format_is_refused(tmp_path):
    (tmp_path / "table.xlsx").write_text("x")
    with pytest.raises(DemoscrubError, match="unknown format '.xlsx'"):
        open_source(tmp_path / "table.xlsx")


def test_folder_without_images_or_openpose_files_is_refused(tmp_path):
    (tmp_path / "readme.md").write_text("nothing here")
    with pytest.raises(DemoscrubError, match="no images"):
        open_source(tmp_path)
