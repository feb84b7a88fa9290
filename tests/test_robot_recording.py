import json
import shutil
import signal
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from demoscrub.cli import record as record_cli
from demoscrub.cli.main import Terminated
from demoscrub.cli.record import record
from demoscrub.data.io import read_demoset
from demoscrub.errors import DemoscrubError
from demoscrub.nao.keypoints import STATE_NAMES, Keypoints, to_state
from demoscrub.nao.limits import JOINT_NAMES
from demoscrub.robot.perception.openpose import read_openpose_file, read_openpose_folder
from demoscrub.robot.recording import (
    ACTION_NAMES,
    AngleTable,
    angle_table,
    read_angles,
    record_demonstrations,
    robot_angles,
)

DATA = Path(__file__).parent / "data" / "openpose"
BODY25 = DATA / "body25"
FRAME0 = "video_000000000000"

# Distinct taught angles per frame (inside the Nao's hardware limits), one row per frame.
ANGLES = np.array(
    [
        [0.10, 0.20, -0.30, -0.40, 0.50, -0.60, 0.70, 0.80],
        [0.11, 0.21, -0.31, -0.41, 0.51, -0.61, 0.71, 0.81],
        [0.12, 0.22, -0.32, -0.42, 0.52, -0.62, 0.72, 0.82],
    ]
)


@pytest.fixture
def frames_dir(tmp_path):
    """Three BODY_25 frames (0 complete, 1 without left wrist, 2 empty) plus a complete frame 3."""
    folder = tmp_path / "openpose"
    shutil.copytree(BODY25, folder)
    document = json.loads((BODY25 / f"{FRAME0}_keypoints.json").read_text())
    document["people"][0]["pose_keypoints_2d"][0] += 1.0  # a different nose: another frame
    (folder / "video_000000000003_keypoints.json").write_text(json.dumps(document))
    return folder


def _angles_csv(path, labels, angles):
    frame = pd.DataFrame(angles, columns=list(JOINT_NAMES))
    if labels is not None:
        frame.insert(0, "frame", labels)
    # Columns deliberately shuffled: matching is by name.
    frame[frame.columns[::-1]].to_csv(path, index=False)
    return path


def test_cli_round_trip_puts_joints_and_angles_in_their_columns(frames_dir, tmp_path):
    labels = [FRAME0, "video_000000000001", "video_000000000003"]
    csv = _angles_csv(tmp_path / "angles.csv", labels, ANGLES)
    out = tmp_path / "demos.csv"
    result = CliRunner().invoke(
        record, [str(frames_dir), "--angles", str(csv), "--out", str(out), "--episode", "take1",
                 "--quiet"]
    )
    assert result.exit_code == 0, result.output
    demos = read_demoset(out)
    assert demos.state_names == list(STATE_NAMES)
    assert demos.action_names == [f"action.{name}" for name in JOINT_NAMES]
    assert list(demos.ids) == [FRAME0, "video_000000000003"]
    assert list(demos.episodes) == ["take1", "take1"]
    expected_state = to_state(read_openpose_file(frames_dir / f"{FRAME0}_keypoints.json"))
    np.testing.assert_allclose(demos.states[0], expected_state)
    np.testing.assert_allclose(demos.actions, ANGLES[[0, 2]])
    # Frame 1 lacks its left wrist and frame 2 its angles row (and its person): both are listed.
    assert "skipped video_000000000001: joints missing" in result.output
    assert "LWrist (0.00)" in result.output
    assert "skipped video_000000000002: no angles" in result.output
    assert "recorded 2 demonstrations from 4 frames (2 skipped)" in result.output


def test_without_frame_column_rows_follow_frame_order(frames_dir, tmp_path):
    angles = np.vstack([ANGLES, ANGLES[:1] + 1.0, ANGLES[:1] - 1.0])
    csv = _angles_csv(tmp_path / "angles.csv", None, angles)
    out = tmp_path / "demos.parquet"
    result = CliRunner().invoke(
        record, [str(frames_dir), "--angles", str(csv), "--out", str(out), "--quiet"]
    )
    assert result.exit_code == 0, result.output
    demos = read_demoset(out)
    np.testing.assert_allclose(demos.actions, angles[[0, 3]])
    assert "1 rows of" in result.output and "matched no frame (first: row 4)" in result.output


def test_frame_numbers_match_regardless_of_zero_padding():
    table = AngleTable(ANGLES, ("7", "frame_2", "0012"))
    np.testing.assert_array_equal(table.lookup(0, "000012"), ANGLES[2])
    np.testing.assert_array_equal(table.lookup(5, "7"), ANGLES[0])
    assert table.lookup(1, "frame_02") is None
    assert table.unmatched(["12", "frame_2"]) == ["7"]


def test_duplicate_frame_in_angle_table_is_refused():
    with pytest.raises(DemoscrubError, match="row 2, column 'frame': frame '01' again"):
        AngleTable(ANGLES, ("1", "2", "01"), "a.csv")


def test_angle_table_names_missing_columns_and_bad_values(tmp_path):
    frame = pd.DataFrame(ANGLES, columns=list(JOINT_NAMES))
    with pytest.raises(DemoscrubError, match="missing angle column.*LElbowRoll, RElbowYaw"):
        angle_table(frame.drop(columns=["RElbowYaw", "LElbowRoll"]), "a.csv")
    frame["RShoulderRoll"] = frame["RShoulderRoll"].astype(object)
    frame.loc[1, "RShoulderRoll"] = "up"
    with pytest.raises(DemoscrubError, match="a.csv: row 1, column 'RShoulderRoll': 'up'"):
        angle_table(frame, "a.csv")
    with pytest.raises(DemoscrubError, match="no such file"):
        read_angles(tmp_path / "none.csv")


def test_angles_are_read_before_estimation_and_images_go_through_the_estimator():
    events = []
    kp = read_openpose_file(BODY25 / f"{FRAME0}_keypoints.json")

    def angles_for(position, label):
        events.append(("angles", label))
        return ANGLES[position]

    def estimate(image, label):
        events.append(("estimate", label))
        assert image.shape == (4, 4, 3)
        return kp

    image = np.zeros((4, 4, 3), dtype=np.uint8)
    result = record_demonstrations([("a", image), ("b", image)], angles_for, estimate)
    assert events == [("angles", "a"), ("estimate", "a"), ("angles", "b"), ("estimate", "b")]
    np.testing.assert_array_equal(result.demoset.actions, ANGLES[:2])


def test_ctrl_c_keeps_what_was_recorded():
    kp = read_openpose_file(BODY25 / f"{FRAME0}_keypoints.json")

    def live():
        yield "a", kp
        yield "b", kp
        raise KeyboardInterrupt

    result = record_demonstrations(live(), lambda position, label: ANGLES[position])
    assert result.interrupted and list(result.demoset.ids) == ["a", "b"]


def test_unusable_angles_skip_the_frame_and_several_people_are_noted():
    crowded = Keypoints(*_crowd_of_two())
    angles = [np.full(8, np.nan), ANGLES[0], ANGLES[1][:7]]
    frames = [("x", crowded), ("y", crowded), ("z", crowded)]
    result = record_demonstrations(frames, lambda position, label: angles[position])
    assert [label for label, _ in result.skipped] == ["x", "z"]
    assert "not 8 finite values" in result.skipped[0][1]
    assert result.crowded == ["y"] and list(result.demoset.ids) == ["y"]


def _crowd_of_two():
    kp = read_openpose_file(DATA / "coco18" / "clip_000000000001_keypoints.json")
    return kp.xy, kp.confidence, kp.names, None, "crowd", kp.people


def test_exactly_one_angle_origin_is_required(frames_dir, tmp_path):
    runner = CliRunner()
    neither = runner.invoke(record, [str(frames_dir), "--out", str(tmp_path / "d.csv")])
    out = str(tmp_path / "d.csv")
    both = runner.invoke(
        record, [str(frames_dir), "--angles", "a.csv", "--robot", "tcp://x", "--out", out]
    )
    for result in (neither, both):
        assert isinstance(result.exception, DemoscrubError)
        assert "exactly one of --angles FILE or --robot URL" in str(result.exception)
    assert not (tmp_path / "d.csv").exists()


def test_no_usable_frame_is_an_error_and_writes_nothing(tmp_path):
    csv = _angles_csv(tmp_path / "angles.csv", None, ANGLES)
    out = tmp_path / "d.csv"
    source = str(BODY25 / "video_000000000002_keypoints.json")
    arguments = [source, "--angles", str(csv), "--out", str(out), "--quiet"]
    result = CliRunner().invoke(record, arguments)
    assert isinstance(result.exception, DemoscrubError)
    assert "no frame could be recorded (1 frames, 1 skipped)" in str(result.exception)
    assert not out.exists()


@pytest.fixture
def simulated_nao():
    pytest.importorskip("qi", reason="qi not installed (pip install 'demoscrub[nao]')")
    from demoscrub.robot.sim import SimulatedMotion, serve

    motion = SimulatedMotion(realtime=False)
    session, url = serve(port=0, motion=motion)
    motion.setStiffnesses(list(JOINT_NAMES), 1.0)
    yield motion, url
    session.close()


def _pose(motion, angles):
    """Put the simulated arms at ``angles``, as a human posing them would."""
    motion.setAngles(list(JOINT_NAMES), angles.tolist(), 1.0)
    motion.step(5.0)


def test_robot_angles_are_read_over_qi_at_each_frame(simulated_nao):
    motion, url = simulated_nao
    keypoints = list(read_openpose_folder(BODY25))

    def performance():
        for i, kp in enumerate(keypoints):
            _pose(motion, ANGLES[i])
            yield kp.source, kp

    with robot_angles(url) as angles_for:
        result = record_demonstrations(performance(), angles_for)
    np.testing.assert_allclose(result.demoset.actions, ANGLES[:1], atol=1e-9)
    assert [label for label, _ in result.skipped] == ["video_000000000001", "video_000000000002"]


def test_cli_records_from_a_robot_url(simulated_nao, tmp_path):
    motion, url = simulated_nao
    _pose(motion, ANGLES[2])
    out = tmp_path / "demos.npz"
    result = CliRunner().invoke(
        record, [str(DATA / "coco18"), "--robot", url, "--out", str(out), "--quiet"]
    )
    assert result.exit_code == 0, result.output
    demos = read_demoset(out)
    assert demos.action_names == list(ACTION_NAMES)
    np.testing.assert_allclose(demos.actions, ANGLES[[2, 2]], atol=1e-9)
    assert "1 frames showed several people" in result.output


def test_cli_runs_mediapipe_on_a_folder_of_photos(tmp_path):
    pytest.importorskip("mediapipe", reason="MediaPipe not installed: demoscrub[pose]")
    data = pytest.importorskip("skimage.data", reason="scikit-image not installed")
    import cv2

    from demoscrub.robot.perception.mediapipe_pose import MediaPipePose

    photo = data.astronaut()
    folder = tmp_path / "photos"
    folder.mkdir()
    for name in ("take_2.png", "take_10.png"):
        assert cv2.imwrite(str(folder / name), cv2.cvtColor(photo, cv2.COLOR_RGB2BGR))
    csv = _angles_csv(tmp_path / "angles.csv", ["take_10", "take_2"], ANGLES[:2])
    out = tmp_path / "demos.csv"
    # Her left wrist is hidden (confidence about 0.13): accepted only with a lower threshold.
    arguments = [str(folder), "--angles", str(csv), "--out", str(out), "--min-confidence", "0.05",
                 "--quiet"]
    result = CliRunner().invoke(record, arguments)
    assert result.exit_code == 0, result.output
    demos = read_demoset(out)
    assert list(demos.ids) == ["take_2", "take_10"]
    np.testing.assert_allclose(demos.actions, ANGLES[[1, 0]])
    with MediaPipePose() as pose:
        expected = to_state(pose.estimate(photo), min_confidence=0.05)
    np.testing.assert_allclose(demos.states, [expected, expected], atol=1e-6)


def test_a_frame_with_a_non_finite_arm_joint_is_skipped_with_its_reason(frames_dir, tmp_path):
    broken = json.loads((frames_dir / f"{FRAME0}_keypoints.json").read_text())
    broken["people"][0]["pose_keypoints_2d"][3 * 3 + 2] = float("nan")  # RElbow confidence
    broken["people"][0]["pose_keypoints_2d"][3 * 10] = float("inf")  # RKnee x, never read
    # As OpenPose's C++ writer spells them.
    (frames_dir / "video_000000000004_keypoints.json").write_text(
        json.dumps(broken).replace("NaN", "nan").replace("Infinity", "inf"))
    labels = [FRAME0, "video_000000000003", "video_000000000004"]
    csv = _angles_csv(tmp_path / "angles.csv", labels, ANGLES)
    out = tmp_path / "demos.csv"
    result = CliRunner().invoke(
        record, [str(frames_dir), "--angles", str(csv), "--out", str(out), "--quiet"]
    )
    assert result.exit_code == 0, result.output
    assert list(read_demoset(out).ids) == [FRAME0, "video_000000000003"]
    assert ("skipped video_000000000004: joints missing or below confidence 0.3: "
            "RElbow (not finite)") in result.output
    assert "recorded 2 demonstrations from 5 frames (3 skipped)" in result.output


def test_a_frame_with_a_non_finite_leg_joint_is_recorded(tmp_path):
    folder = tmp_path / "clip"
    folder.mkdir()
    document = json.loads((BODY25 / f"{FRAME0}_keypoints.json").read_text())
    document["people"][0]["pose_keypoints_2d"][3 * 11 + 2] = float("nan")  # RAnkle confidence
    (folder / f"{FRAME0}_keypoints.json").write_text(json.dumps(document))
    result = record_demonstrations(read_frames(folder), lambda position, label: ANGLES[0])
    assert result.skipped == [] and list(result.demoset.ids) == [FRAME0]


def read_frames(folder):
    return ((kp.source, kp) for kp in read_openpose_folder(folder))


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_keep_what_was_recorded_and_exit_128_plus_the_signal(
    monkeypatch, tmp_path, signum
):
    kp = read_openpose_file(BODY25 / f"{FRAME0}_keypoints.json")

    class Live(list):
        frame_count, continuous, gives_keypoints = None, True, True

        def __iter__(self):
            yield "a", kp
            yield "b", kp
            raise Terminated(signum)

    monkeypatch.setattr(record_cli, "open_source", lambda source: Live())
    csv = _angles_csv(tmp_path / "angles.csv", None, ANGLES[:2])
    out = tmp_path / "demos.csv"
    result = CliRunner().invoke(
        record, ["webcam:0", "--angles", str(csv), "--out", str(out), "--quiet"]
    )
    assert result.exit_code == 128 + signum
    assert list(read_demoset(out).ids) == ["a", "b"]
    name = signal.Signals(signum).name
    assert result.stderr.splitlines() == [
        f"demoscrub: stopped by {name} after 2 frames; what was recorded is in {out}"
    ]
