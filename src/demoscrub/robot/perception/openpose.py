"""OpenPose output files: one JSON document per frame, as ``openpose --write_json`` writes them.

Layout: ``{"version": 1.3, "people": [{"person_id": [-1], "pose_keypoints_2d": [x, y, c, ...]}]}``.
The body model is told apart by the number of keypoints (BODY_25 or COCO-18). Coordinates are
taken as pixels, OpenPose's default; files written with ``--keypoint_scale`` other than 0 are not
told apart and would give states in other units.

A number that is not finite (NaN or infinite, however spelled: OpenPose's C++ writer gives ``nan``
and ``inf``, Python's ``NaN`` and ``Infinity``, an edited file ``null``) makes only its own joint
unusable, and only when demoscrub reads that joint: a frame is never refused for it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from demoscrub.errors import DemoscrubError
from demoscrub.nao.keypoints import ARM_JOINTS, TORSO_JOINTS, Keypoints, frame_order_key

_SHARED_INDEX = {
    "Neck": 1,
    "RShoulder": 2,
    "RElbow": 3,
    "RWrist": 4,
    "LShoulder": 5,
    "LElbow": 6,
    "LWrist": 7,
}

#: Keypoint index of each joint demoscrub uses, per body model, keyed by the model's keypoint count.
BODY_MODELS: dict[int, tuple[str, dict[str, int]]] = {
    25: ("BODY_25", {**_SHARED_INDEX, "RHip": 9, "LHip": 12}),
    18: ("COCO-18", {**_SHARED_INDEX, "RHip": 8, "LHip": 11}),
}

JOINTS: tuple[str, ...] = ARM_JOINTS + TORSO_JOINTS

FILE_SUFFIX = "_keypoints.json"


def _person_joints(flat: object, source: str) -> tuple[np.ndarray, np.ndarray]:
    """xy [J, 2] and confidence [J] from one person's ``pose_keypoints_2d``, rows as in JOINTS."""
    try:
        values = np.asarray(flat, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DemoscrubError(f"{source}: pose_keypoints_2d holds non-numbers") from exc
    count = values.size // 3
    if values.ndim != 1 or values.size % 3 or count not in BODY_MODELS:
        raise DemoscrubError(
            f"{source}: pose_keypoints_2d has {values.size} numbers; expected 3 x 25 (BODY_25) "
            "or 3 x 18 (COCO-18)"
        )
    index = BODY_MODELS[count][1]
    triples = values.reshape(count, 3)[[index[name] for name in JOINTS]]
    xy, confidence = triples[:, :2].copy(), triples[:, 2].copy()
    # OpenPose writes an undetected joint as 0, 0, 0: (0, 0) is no position.
    broken = ~np.isfinite(triples).all(axis=1)
    undetected = (confidence <= 0) & ~broken
    xy[undetected | broken] = np.nan
    confidence[undetected] = 0.0
    confidence[broken] = np.nan
    return xy, confidence


def _prominence(xy: np.ndarray, confidence: np.ndarray) -> tuple[float, float]:
    """Rank people by summed joint confidence, then by the area their detected joints span."""
    seen = xy[confidence > 0]
    area = float(np.prod(np.ptp(seen, axis=0))) if len(seen) > 1 else 0.0
    return float(np.nansum(confidence)), area


def parse_openpose(document: object, source: str = "<memory>") -> Keypoints:
    """Keypoints of the most prominent person in one decoded OpenPose JSON document.

    ``people`` empty gives Keypoints with ``people == 0`` (``to_state`` then reports "no person
    detected"); with several people the one with the highest summed confidence is kept and
    ``people`` tells how many there were.
    """
    if not isinstance(document, dict) or not isinstance(document.get("people"), list):
        raise DemoscrubError(f"{source}: not an OpenPose keypoint file (no 'people' list)")
    candidates = []
    for k, person in enumerate(document["people"]):
        if not isinstance(person, dict) or "pose_keypoints_2d" not in person:
            raise DemoscrubError(f"{source}: person {k} has no 'pose_keypoints_2d'")
        candidates.append(_person_joints(person["pose_keypoints_2d"], f"{source}: person {k}"))
    if not candidates:
        return Keypoints(
            np.full((len(JOINTS), 2), np.nan), np.zeros(len(JOINTS)), JOINTS, source=source,
            people=0,
        )
    xy, confidence = max(candidates, key=lambda c: _prominence(*c))
    return Keypoints(xy, confidence, JOINTS, source=source, people=len(candidates))


# nan, -nan, inf, -inf, infinity as bare words (C++ streams write them so), not inside a string.
_BARE_NON_FINITE = re.compile(r'(?<![\w."])(-?)(nan|inf(?:inity)?)(?![\w."])', re.IGNORECASE)


def _json_with_bare_non_finite(text: str) -> object:
    """``json.loads``, also accepting the NaN and infinity that OpenPose's C++ writer spells as
    bare ``nan``/``inf`` (JSON has no such words; Python's own ``NaN``/``Infinity`` it accepts)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        repaired = _BARE_NON_FINITE.sub(
            lambda m: "NaN" if m[2].lower() == "nan" else f"{m[1]}Infinity", text
        )
        if repaired == text:
            raise
        try:
            return json.loads(repaired)
        except json.JSONDecodeError:
            raise exc from None


def frame_label(path: Path) -> str:
    """The frame's name: the file name without ``_keypoints.json`` (or ``.json``)."""
    name = path.name
    return name[: -len(FILE_SUFFIX)] if name.endswith(FILE_SUFFIX) else path.stem


def read_openpose_file(path: str | os.PathLike) -> Keypoints:
    """Keypoints from one OpenPose JSON file; ``source`` is its frame label."""
    path = Path(path)
    try:
        document = _json_with_bare_non_finite(path.read_text())
    except FileNotFoundError as exc:
        raise DemoscrubError(f"{path}: no such file") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DemoscrubError(f"{path}: malformed JSON: {exc}") from exc
    return dataclasses.replace(parse_openpose(document, source=str(path)), source=frame_label(path))


def openpose_files(folder: str | os.PathLike) -> list[Path]:
    """The ``*_keypoints.json`` files of ``folder`` in frame order."""
    return sorted(Path(folder).glob(f"*{FILE_SUFFIX}"), key=lambda p: frame_order_key(p.name))


def read_openpose_folder(folder: str | os.PathLike) -> Iterator[Keypoints]:
    """Keypoints of each frame of an OpenPose output folder, in frame order."""
    files = openpose_files(folder)
    if not files:
        raise DemoscrubError(f"{folder}: no OpenPose files (*{FILE_SUFFIX})")
    return (read_openpose_file(path) for path in files)
