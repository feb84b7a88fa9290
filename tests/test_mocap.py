"""The motion-capture regime: pybullet's humanoid clips (experiments/mocap.py) and the ``mocap``
sets of the generator (experiments/generator.py)."""

import json
import sys

import numpy as np
import pandas as pd
import pytest
from sklearn.metrics import roc_auc_score

from demoscrub.detectors.registry import detect
from demoscrub.errors import DemoscrubError
from demoscrub.experiments import mocap
from demoscrub.experiments.generator import (
    ERROR_KINDS,
    FRAMES_PER_EPISODE,
    LAG_FRAMES,
    MIN_MISLEADING_DISTANCE,
    MOCAP_BLOCKS,
    SMALL_SIZES,
    PosePool,
    capture_step,
    generate_benchmark,
    misleading_actions,
    time_blocks,
    write_benchmark,
)
from demoscrub.nao.kinematics import forward_kinematics
from demoscrub.nao.limits import HARDWARE_LIMITS
from demoscrub.policies.fit import fit_policy

#: Humanoid link indices in pybullet's own DeepMimic example (humanoid_stable_pd.py).
LINKS = {"chest": 1, "right_shoulder": 6, "right_elbow": 7, "right_wrist": 8,
         "left_shoulder": 12, "left_elbow": 13, "left_wrist": 14}
JOINTS = {"chest": 1, "neck": 2, "right_hip": 3, "right_knee": 4, "right_ankle": 5,
          "right_shoulder": 6, "right_elbow": 7, "left_hip": 9, "left_knee": 10,
          "left_ankle": 11, "left_shoulder": 12, "left_elbow": 13}


@pytest.fixture(scope="module")
def clips():
    return {clip.name: clip for clip in mocap.read_clips()}


@pytest.fixture(scope="module")
def bench():
    return generate_benchmark("mocap", small=True, seed=0)


def in_limits(angles):
    return ((angles >= HARDWARE_LIMITS[:, 0]) & (angles <= HARDWARE_LIMITS[:, 1])).all()


# --- parsing and conventions ------------------------------------------------------------------

def frame(elbow=0.0, **rotations):
    """One frame of identity rotations, ``elbow`` on both elbows, other rotations as given."""
    values = []
    for joint, width in mocap.FRAME_LAYOUT:
        if joint in rotations:
            values += list(rotations[joint])
        elif width == 4:
            values += [1.0, 0.0, 0.0, 0.0]
        elif joint.endswith("elbow"):
            values.append(elbow)
        else:
            values += [1 / 30] if joint == "duration" else [0.0] * width
    return values


def test_a_frame_is_44_numbers_in_deepmimics_layout():
    assert mocap.FRAME_WIDTH == 44
    clip = mocap.parse_clip(json.dumps({"Frames": [frame(0.5, right_shoulder=[2, 0, 0, 0])]}), "x")
    assert clip.frame_duration == pytest.approx(1 / 30)
    assert clip.hinges["left_elbow"][0] == clip.hinges["right_elbow"][0] == 0.5
    np.testing.assert_allclose(clip.rotations["right_shoulder"][0], [1, 0, 0, 0])


def test_every_used_clip_parses_into_unit_quaternions(clips):
    assert list(clips) == list(mocap.CLIPS)
    for clip in clips.values():
        assert len(clip) >= 25 and clip.frame_duration > 0
        for quaternion in clip.rotations.values():
            np.testing.assert_allclose(np.linalg.norm(quaternion, axis=1), 1.0, atol=1e-12)


def test_rest_arms_hang_and_a_positive_elbow_swings_the_forearm_forward():
    rest = mocap.parse_clip(json.dumps({"Frames": [frame(np.pi / 2)]}), "rest")
    upper, forearm = mocap.arm_directions(rest)
    np.testing.assert_allclose(upper[0], [[0, 0, -1], [0, 0, -1]], atol=1e-12)
    np.testing.assert_allclose(forearm[0], [[1, 0, 0], [1, 0, 0]], atol=1e-12)
    # A quarter turn of the left shoulder about the humanoid's x (forward) lifts it to the left.
    half = np.sqrt(0.5)
    out = mocap.parse_clip(json.dumps({"Frames": [frame(left_shoulder=[half, half, 0, 0])]}), "o")
    np.testing.assert_allclose(mocap.arm_directions(out)[0][0, 0], [0, 1, 0], atol=1e-12)


def test_arm_directions_are_those_of_pybullets_own_humanoid(clips):
    import pybullet
    import pybullet_data

    client = pybullet.connect(pybullet.DIRECT)
    try:
        humanoid = pybullet.loadURDF(f"{pybullet_data.getDataPath()}/humanoid/humanoid.urdf",
                                     useFixedBase=True, physicsClientId=client,
                                     flags=pybullet.URDF_MAINTAIN_LINK_ORDER)
        for clip in (clips["walk"], clips["dance_a"]):
            upper, forearm = mocap.arm_directions(clip)
            for f in range(0, len(clip), 7):
                positions = [[*clip.rotations[j][f, 1:], clip.rotations[j][f, 0]]
                             if j in clip.rotations else [clip.hinges[j][f]] for j in JOINTS]
                pybullet.resetJointStatesMultiDof(humanoid, list(JOINTS.values()), positions,
                                                  physicsClientId=client)
                link = {name: pybullet.getLinkState(humanoid, index, physicsClientId=client)
                        for name, index in LINKS.items()}
                chest = np.array(pybullet.getMatrixFromQuaternion(link["chest"][5])).reshape(3, 3)
                for arm, side in enumerate(("left", "right")):
                    joints = [np.array(link[f"{side}_{j}"][4]) for j in ("shoulder", "elbow",
                                                                         "wrist")]
                    for got, (a, b) in ((upper, joints[:2]), (forearm, joints[1:])):
                        want = mocap.HUMANOID_TO_TORSO @ chest.T @ (b - a)
                        np.testing.assert_allclose(got[f, arm], want / np.linalg.norm(want),
                                                   atol=1e-5)
    finally:
        pybullet.disconnect(client)


def test_the_walk_clips_arms_hang_and_swing_in_antiphase(clips):
    upper, _ = mocap.arm_directions(clips["walk"])
    assert (upper[..., 2] < -0.85).all()
    swing = upper[..., 0]
    assert (swing.max(axis=0) - swing.min(axis=0) > 0.5).all()
    assert np.corrcoef(swing[:, 0], swing[:, 1])[0, 1] < -0.9
    assert (upper[:, 0, 1] > 0).all() and (upper[:, 1, 1] < 0).all()  # left arm on the left


@pytest.mark.parametrize(("text", "message"), [
    ("{", "not a DeepMimic motion clip"),
    (json.dumps({"Frames": [[0.1] * 43]}), "expected frames of 44 numbers"),
    (json.dumps({"Frames": [frame(), frame()[:1] + [float("nan")] + frame()[2:]]}),
     "frame 1 holds a non-finite number"),
    (json.dumps({"Frames": [frame(chest=[0, 0, 0, 0])]}), "frame 0 has a chest quaternion"),
])
def test_a_damaged_clip_is_refused_with_its_reason(tmp_path, text, message):
    (tmp_path / "humanoid3d_bad.txt").write_text(text)
    with pytest.raises(DemoscrubError, match=message) as caught:
        mocap.read_clip("bad", tmp_path)
    assert str(caught.value).startswith(str(tmp_path / "humanoid3d_bad.txt"))


def test_without_pybullet_the_regime_names_the_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pybullet_data", None)
    with pytest.raises(DemoscrubError, match=r"pip install 'demoscrub\[mocap\]'") as caught:
        generate_benchmark("mocap", small=True)
    assert "\n" not in str(caught.value)


def test_the_used_clips_are_exactly_the_standing_ones():
    shipped = sorted(p.name[len("humanoid3d_"):-len(".txt")]
                     for p in mocap.motions_folder().glob("humanoid3d_*.txt"))
    standing = [name for name in shipped if mocap.standing(mocap.read_clip(name))]
    assert sorted(standing) == sorted(mocap.CLIPS)
    assert {"backflip", "cartwheel", "crawl", "roll"} <= set(shipped) - set(standing)


# --- retargeting ------------------------------------------------------------------------------

def nao_directions(angles):
    """Unit shoulder-to-elbow and elbow-to-wrist directions ``[n, 2, 3]`` of Nao angles."""
    points = forward_kinematics(angles)
    upper = np.stack([points[:, 1] - points[:, 0], points[:, 4] - points[:, 3]], axis=1)
    forearm = np.stack([points[:, 2] - points[:, 1], points[:, 5] - points[:, 4]], axis=1)
    return (upper / np.linalg.norm(upper, axis=-1, keepdims=True),
            forearm / np.linalg.norm(forearm, axis=-1, keepdims=True))


def test_retargeting_inverts_the_nao_kinematics():
    rng = np.random.default_rng(0)
    angles = rng.uniform(HARDWARE_LIMITS[:, 0], HARDWARE_LIMITS[:, 1], size=(2000, 8))
    angles[:, [3, 7]] = np.clip(angles[:, [3, 7]], -1.5, 1.5)
    angles[:, 3] = np.minimum(angles[:, 3], -0.2)  # ElbowYaw shows only on a bent elbow
    angles[:, 7] = np.maximum(angles[:, 7], 0.2)
    np.testing.assert_allclose(mocap.retarget(*nao_directions(angles)), angles, atol=1e-9)


def test_the_nao_copies_every_clip_frame_where_its_limits_allow(clips):
    reached = 0
    for clip in clips.values():
        upper, forearm = mocap.arm_directions(clip)
        angles = mocap.retarget(upper, forearm)
        inside = ((angles >= HARDWARE_LIMITS[:, 0]) & (angles <= HARDWARE_LIMITS[:, 1])).all(1)
        got_upper, got_forearm = nao_directions(angles[inside])
        np.testing.assert_allclose(got_upper, upper[inside], atol=1e-9)
        np.testing.assert_allclose(got_forearm, forearm[inside], atol=1e-9)
        poses = mocap.nao_poses(clip)
        assert in_limits(poses)
        # 1e-12, not bit for bit: numpy's vector paths may round the two calls' sums differently.
        np.testing.assert_allclose(poses[inside], angles[inside], rtol=0, atol=1e-12)
        reached += inside.sum()
    assert reached > 50


# --- the mocap regime -------------------------------------------------------------------------

def test_mocap_sets_have_the_sizes_columns_and_behaviours_of_the_clips(bench):
    assert (len(bench.clean), len(bench.reference), len(bench.test)) == (
        SMALL_SIZES.train, SMALL_SIZES.reference, SMALL_SIZES.test)
    for demos in (bench.clean, bench.reference, bench.test):
        assert set(demos.extra["behaviour"]) == set(mocap.CLIPS)
        assert {"performer", "frame"} <= set(demos.extra.columns)
        assert in_limits(demos.actions)


def test_each_set_takes_its_own_time_block_of_every_clip(bench, clips):
    blocks = {name: time_blocks(len(clip), capture_step(clip)) for name, clip in clips.items()}
    assert [part for part, _ in MOCAP_BLOCKS] == ["reference", "train", "test"]
    for part, demos in (("train", bench.clean), ("reference", bench.reference),
                        ("test", bench.test)):
        for name, frames in demos.extra.groupby("behaviour")["frame"]:
            start, stop = blocks[name][part]
            assert start <= frames.min() and frames.max() < stop, (part, name)
    for name, block in blocks.items():
        spans = sorted(block.values())
        assert spans[0][0] == 0 and spans[-1][1] == len(clips[name])
        assert all(a[1] == b[0] for a, b in zip(spans, spans[1:], strict=False))


def test_an_episode_is_consecutive_captures_of_one_clip_by_one_performer(bench, clips):
    frame = bench.clean.to_frame()
    assert (frame.groupby("episode")[["behaviour", "performer"]].nunique() == 1).all().all()
    _, counts = np.unique(bench.clean.episodes, return_counts=True)
    assert (counts == FRAMES_PER_EPISODE).all()
    for (_, name), frames in frame.groupby(["episode", "behaviour"])["frame"]:
        assert set(np.diff(frames.to_numpy())) == {capture_step(clips[name])}
    performers = [set(d.extra["performer"]) for d in (bench.clean, bench.reference, bench.test)]
    assert len(performers[0]) == SMALL_SIZES.train_performers
    assert not (performers[0] & performers[1] or performers[0] & performers[2]
                or performers[1] & performers[2])


def test_the_true_angles_are_the_retargeted_clip_frames(bench, clips):
    poses = {name: mocap.nao_poses(clip) for name, clip in clips.items()}
    extra = bench.clean.extra
    want = np.array([poses[b][f] for b, f in zip(extra["behaviour"], extra["frame"], strict=True)])
    np.testing.assert_array_equal(bench.truth, want)


def test_a_seed_reproduces_the_mocap_benchmark(bench):
    again = generate_benchmark("mocap", small=True, seed=0)
    for share in (0.08, 0.32):
        pd.testing.assert_frame_equal(again.corrupted[share].to_frame(),
                                      bench.corrupted[share].to_frame())
    pd.testing.assert_frame_equal(again.test.to_frame(), bench.test.to_frame())
    other = generate_benchmark("mocap", small=True, seed=1)
    assert not np.allclose(other.clean.states, bench.clean.states)


def test_written_mocap_files_name_the_data(bench, tmp_path):
    write_benchmark(bench, tmp_path)
    meta = json.loads((tmp_path / "benchmark.json").read_text())
    assert meta["regime"] == "mocap" and meta["behaviours"] == list(mocap.CLIPS)
    assert "pybullet" in meta["motion_capture"]["source"]
    assert meta["frames_per_episode"] == FRAMES_PER_EPISODE
    assert "motion capture" in (tmp_path / "README.md").read_text()


@pytest.mark.parametrize("kind", ERROR_KINDS)
def test_every_error_kind_corrupts_labelled_rows_in_mocap(kind):
    bench = generate_benchmark("mocap", small=True, seed=0, errors=(kind,))
    for share in (0.08, 0.32):
        labels, demos = bench.labels[share], bench.corrupted[share]
        misleading = labels["misleading"].to_numpy() == 1
        asked = round(share * SMALL_SIZES.train)
        assert asked <= misleading.sum() < asked + FRAMES_PER_EPISODE
        assert set(labels["kind"][misleading]) == {kind}
        assert set(labels["kind"][~misleading]) == {""}
        changed = ((demos.actions != bench.clean.actions).any(axis=1)
                   | (demos.states != bench.clean.states).any(axis=1))
        np.testing.assert_array_equal(changed, misleading)
        np.testing.assert_allclose(labels["angle_error"],
                                   np.linalg.norm(demos.actions - bench.truth, axis=1))
        assert in_limits(demos.actions)
    if kind in ("glitch", "wrong-behaviour"):
        assert (labels["angle_error"][misleading] >= MIN_MISLEADING_DISTANCE).all()
    if kind == "lag":
        clean, episodes = bench.clean.actions, bench.clean.episodes
        for row in np.flatnonzero(misleading):
            assert any(episodes[row + d] == episodes[row]
                       and np.array_equal(demos.actions[row], clean[row + d])
                       for d in range(LAG_FRAMES[0], LAG_FRAMES[1] + 1))


def test_a_misleading_demonstrator_records_another_behaviours_pose_from_the_pool():
    middle = HARDWARE_LIMITS.mean(axis=1)
    pool = PosePool(np.array([0, 1, 2]), np.stack([middle, middle + 0.5, middle - 0.5]))
    truth = np.repeat(middle[None], 50, axis=0)
    recorded = misleading_actions(truth, np.zeros(50, dtype=int), np.zeros(50),
                                  np.random.default_rng(0), draw_poses=pool)
    assert {tuple(r) for r in recorded} == {tuple(middle + 0.5), tuple(middle - 0.5)}


def test_a_residual_detector_finds_the_glitches_of_the_mocap_regime(bench):
    train = bench.corrupted[0.08]
    policy, _ = fit_policy(train, "nao-imitation", seed=0)
    scores = detect("cv-residual", policy, train, bench.reference, seed=0, quiet=True)
    assert roc_auc_score(bench.labels[0.08]["misleading"], -scores.score) > 0.9
