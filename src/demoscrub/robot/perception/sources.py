"""Where frames come from: an image, a folder of images, a video, a webcam, or OpenPose JSON files.

Every source iterates over ``(frame_label, item)`` pairs in frame order. For images, video and
webcams the item is an RGB uint8 image [H, W, 3] for a pose estimator; OpenPose sources already
hold the joints and give :class:`~demoscrub.nao.keypoints.Keypoints`. Frame labels become
demonstration ids: the file name without suffix, or ``<video stem>_<frame index>`` (zero-padded to
6 digits) for video and ``webcam<index>_<frame index>`` for a camera.
"""

from __future__ import annotations

import abc
import os
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from demoscrub.errors import DemoscrubError
from demoscrub.nao.keypoints import Keypoints, frame_order_key
from demoscrub.robot.perception.openpose import frame_label, openpose_files, read_openpose_file

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")

Frame = tuple[str, np.ndarray | Keypoints]


def _cv2():
    try:
        import cv2
    except ImportError as exc:
        raise DemoscrubError(
            "reading images, video or a webcam needs OpenCV: pip install 'demoscrub[pose]'"
        ) from exc
    return cv2


def read_image(path: str | os.PathLike) -> np.ndarray:
    """An image file as RGB uint8 [H, W, 3] (grey images are expanded, alpha is dropped)."""
    cv2 = _cv2()
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DemoscrubError(f"{path}: cannot be read as an image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class FrameSource(abc.ABC):
    """What every source offers besides iterating over its frames.

    Attributes
    ----------
    frame_count
        Number of frames when known beforehand (for progress bars), else None.
    continuous
        True when consecutive frames follow one performer in time (video, webcam), so an
        estimator may track instead of detecting afresh.
    gives_keypoints
        True when the items are Keypoints rather than images.
    """

    frame_count: int | None = None
    continuous = False
    gives_keypoints = False

    @abc.abstractmethod
    def __iter__(self) -> Iterator[Frame]:
        """``(frame_label, image or Keypoints)`` in frame order."""


class ImageFiles(FrameSource):
    """One image file, or the image files of a folder in frame order (``f2`` before ``f10``)."""

    def __init__(self, path: str | os.PathLike) -> None:
        path = Path(path)
        if path.is_dir():
            self.files = sorted(
                (p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
                key=lambda p: frame_order_key(p.name),
            )
            if not self.files:
                raise DemoscrubError(
                    f"{path}: no images ({', '.join(IMAGE_SUFFIXES)}) or OpenPose JSON files"
                )
        else:
            self.files = [path]
        self.frame_count = len(self.files)

    def __iter__(self) -> Iterator[Frame]:
        for path in self.files:
            yield path.stem, read_image(path)


class _Capture(FrameSource):
    """Frames read with ``cv2.VideoCapture`` until the stream ends."""

    continuous = True

    def __init__(self, target: str | int, name: str, prefix: str) -> None:
        self.target, self.name, self.prefix = target, name, prefix

    def _open(self):
        cv2 = _cv2()
        capture = cv2.VideoCapture(self.target)
        if not capture.isOpened():
            capture.release()
            what = "a video" if isinstance(self.target, str) else "a camera"
            raise DemoscrubError(f"{self.name}: cannot be opened as {what}")
        return cv2, capture

    def __iter__(self) -> Iterator[Frame]:
        cv2, capture = self._open()
        try:
            index = 0
            while True:
                ok, bgr = capture.read()
                if not ok:
                    return
                yield f"{self.prefix}_{index:06d}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                index += 1
        finally:
            capture.release()


class VideoFile(_Capture):
    """The frames of a video file."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        super().__init__(str(self.path), str(self.path), self.path.stem)
        cv2, capture = self._open()
        # Containers may not store a frame count (0) or estimate it; it only sizes a progress bar.
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        capture.release()
        self.frame_count = count if count > 0 else None


class Webcam(_Capture):
    """Live frames from camera ``index`` until it stops delivering (or the caller stops)."""

    def __init__(self, index: int) -> None:
        self.index = index
        super().__init__(index, f"webcam {index}", f"webcam{index}")


class OpenPoseFiles(FrameSource):
    """Keypoints from one OpenPose JSON file or from a folder of ``*_keypoints.json`` files."""

    gives_keypoints = True

    def __init__(self, path: str | os.PathLike) -> None:
        path = Path(path)
        self.files = openpose_files(path) if path.is_dir() else [path]
        self.frame_count = len(self.files)

    def __iter__(self) -> Iterator[Frame]:
        for path in self.files:
            yield frame_label(path), read_openpose_file(path)


def open_source(spec: str | os.PathLike) -> FrameSource:
    """The source ``spec`` names: ``webcam:N``, an image, a video, an OpenPose JSON file, or a
    folder of OpenPose JSON files (preferred when present) or of images."""
    camera = re.fullmatch(r"webcam:(\d+)", str(spec))
    if camera:
        return Webcam(int(camera[1]))
    path = Path(spec)
    if not path.exists():
        raise DemoscrubError(
            f"{path}: no such file or folder (expected an image, a video, a folder of images or "
            "OpenPose JSON files, or webcam:N)"
        )
    if path.is_dir():
        return OpenPoseFiles(path) if openpose_files(path) else ImageFiles(path)
    suffix = path.suffix.lower()
    if suffix in IMAGE_SUFFIXES:
        return ImageFiles(path)
    if suffix in VIDEO_SUFFIXES:
        return VideoFile(path)
    if suffix == ".json":
        return OpenPoseFiles(path)
    raise DemoscrubError(
        f"{path}: unknown format {suffix!r}; expected an image ({', '.join(IMAGE_SUFFIXES)}), "
        f"a video ({', '.join(VIDEO_SUFFIXES)}) or OpenPose .json"
    )
