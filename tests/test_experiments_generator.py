"""The Nao behaviour-imitation benchmark: behaviours, performer and camera, generated sets, files.

Sections follow the modules of demoscrub.experiments: behaviours, performer, generator, and the
``benchmark nao-imitation`` command.
"""

import hashlib
import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from sklearn.neighbors import KNeighborsRegressor

from demoscrub.cli.experiments import benchmark
from demoscrub.data.io import read_demoset
from demoscrub.errors import DemoscrubError
from demoscrub.experiments import generator
from demoscrub.experiments.behaviours import (
    BEHAVIOURS,
    behaviour_frequencies,
    behaviour_means,
    behaviour_spreads,
    mirror_arm,
    sample_behaviours,
    sample_poses,
)
from demoscrub.experiments.generator import (
    ACTION_NAMES,
    CARELESS_ERROR_STD,
    DEFAULT_REGIMES,
    ERROR_KINDS,
    FRAMES_PER_EPISODE,
    LAG_FRAMES,
    MIN_MISLEADING_DISTANCE,
    MISLEADING_SHARES,
    OFFSET_JOINTS,
    OFFSET_RAD,
    REGIMES,
    RUN_FRAMES,
    SHARED_ERROR_SHARE,
    SMALL_SIZES,
    generate_benchmark,
    kinesthetic_actions,
    misleading_actions,
    misleading_order,
    write_benchmark,
)
from demoscrub.experiments.performer import (
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    KEYPOINT_NOISE_PX,
    OTHER_SIDE,
    SNAP_KEYPOINTS,
    STATE_KEYPOINTS,
    STATE_NAMES,
    Body,
    Camera,
    arm_keypoints,
    keypoint_noise,
    observe,
    project,
    sample_bodies,
    sample_cameras,
)
from demoscrub.nao.keypoints import swap_sides
from demoscrub.nao.kinematics import KEYPOINT_NAMES, forward_kinematics, mirror_angles
from demoscrub.nao.limits import HARDWARE_LIMITS

ROW = {name: i for i, name in enumerate(KEYPOINT_NAMES)}
MEANS = dict(zip([b.name for b in BEHAVIOURS], behaviour_means(), strict=True))


@pytest.fixture(scope="module")
def small():
    return {regime: generate_benchmark(regime, small=True, seed=0) for regime in REGIMES}


_GENERATED = {}


def generated(regime, errors):
    """The small benchmark of seed 0 with the error kinds ``errors``, generated once."""
    if (regime, errors) not in _GENERATED:
        _GENERATED[regime, errors] = generate_benchmark(regime, small=True, seed=0, errors=errors)
    return _GENERATED[regime, errors]


def in_limits(angles):
    return ((angles >= HARDWARE_LIMITS[:, 0]) & (angles <= HARDWARE_LIMITS[:, 1])).all()


# --- behaviours -------------------------------------------------------------------------------

def test_behaviour_means_lie_inside_the_hardware_limits():
    assert in_limits(behaviour_means())
    assert (behaviour_spreads() > 0).all()
    assert behaviour_frequencies().sum() == pytest.approx(1.0)


def wrist_above_shoulder(name, side):
    points = forward_kinematics(MEANS[name])
    return points[ROW[side + "Wrist"], 2] - points[ROW[side + "Shoulder"], 2]


@pytest.mark.parametrize("side", "LR")
def test_behaviours_show_what_their_names_say(side):
    assert wrist_above_shoulder("arms raised", side) > 100
    assert wrist_above_shoulder("arms down", side) < -100
    forward = forward_kinematics(MEANS["arms forward"])
    assert forward[ROW[side + "Wrist"], 0] > 140
    out = forward_kinematics(MEANS["arms out to the side"])
    assert abs(out[ROW[side + "Wrist"], 1]) > abs(out[ROW[side + "Shoulder"], 1]) + 120
    together = forward_kinematics(MEANS["hands together"])
    assert abs(together[ROW[side + "Wrist"], 1]) < abs(together[ROW[side + "Elbow"], 1])


def test_waving_raises_the_forearm_of_one_arm_only():
    for side, other in (("L", "R"), ("R", "L")):
        points = forward_kinematics(MEANS[f"waving ({'left' if side == 'L' else 'right'})"])
        assert points[ROW[side + "Wrist"], 2] > points[ROW[side + "Elbow"], 2] + 30
        assert points[ROW[other + "Wrist"], 2] < points[ROW[other + "Shoulder"], 2] - 100


def test_one_arm_behaviours_come_in_mirror_image_pairs():
    for name, mean in MEANS.items():
        if name.endswith("(left)"):
            twin = MEANS[name.replace("(left)", "(right)")]
            np.testing.assert_allclose(mirror_arm(mean[:4]), twin[4:])
            np.testing.assert_allclose(mirror_arm(mean[4:]), twin[:4])


def test_the_mirror_pose_exchanges_the_arms_and_undoes_itself():
    left, right = MEANS["hand raised (left)"], MEANS["hand raised (right)"]
    np.testing.assert_allclose(mirror_angles(left), right)
    np.testing.assert_allclose(mirror_angles(mirror_angles(right)), right)
    pitch = [0, 4]
    np.testing.assert_array_equal(mirror_angles(left)[pitch], left[[4, 0]])
    assert in_limits(mirror_angles(sample_poses(sample_behaviours(500, np.random.default_rng(0)),
                                              np.random.default_rng(1))))


def test_sampled_poses_stay_in_the_limits_and_centre_on_the_behaviour():
    rng = np.random.default_rng(0)
    behaviour = sample_behaviours(5000, rng)
    assert in_limits(sample_poses(behaviour, rng))
    forward = [b.name for b in BEHAVIOURS].index("arms forward")
    poses = sample_poses(np.full(4000, forward), rng)
    pitch_and_yaw = [0, 2, 4, 6]
    np.testing.assert_allclose(poses[:, pitch_and_yaw].mean(0),
                               behaviour_means()[forward, pitch_and_yaw], atol=0.02)
    np.testing.assert_allclose(poses[:, 0].std(), behaviour_spreads()[forward, 0], rtol=0.1)


# --- performer and camera ---------------------------------------------------------------------

def frontal_camera(n, distance=2500.0, focal=550.0):
    rotation = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
    return Camera(
        position=np.tile([distance, 0.0, 0.0], (n, 1)),
        rotation=np.tile(rotation, (n, 1, 1)),
        focal=np.full(n, focal),
        principal=np.tile([IMAGE_WIDTH / 2, IMAGE_HEIGHT / 2], (n, 1)),
    )


def test_performer_limbs_point_like_the_naos_with_the_performers_lengths():
    rng = np.random.default_rng(1)
    angles = sample_poses(sample_behaviours(300, rng), rng)
    body = sample_bodies(300, rng)
    human, nao = arm_keypoints(angles, body), forward_kinematics(angles)
    for side in "LR":
        s, e, w = (ROW[side + j] for j in ("Shoulder", "Elbow", "Wrist"))
        np.testing.assert_allclose(np.abs(human[:, s, 1]), body.half_shoulder_width)
        for (a, b), length in (((s, e), body.upper_arm), ((e, w), body.forearm)):
            limb = human[:, b] - human[:, a]
            np.testing.assert_allclose(np.linalg.norm(limb, axis=1), length)
            robot = nao[:, b] - nao[:, a]
            cosine = (limb * robot).sum(1) / length / np.linalg.norm(robot, axis=1)
            np.testing.assert_allclose(cosine, 1.0)


def test_pinhole_projection_of_a_frontal_camera_has_the_closed_form():
    points = np.array([[[0, 0, 0], [0, 200, 0], [0, 0, 300], [500, 100, 0]]], dtype=float)
    pixels = project(points, frontal_camera(1))[0]
    f, d = 550.0, 2500.0
    np.testing.assert_allclose(pixels[0], [320, 240])
    np.testing.assert_allclose(pixels[1], [320 + f * 200 / d, 240])  # the performer's left: right
    np.testing.assert_allclose(pixels[2], [320, 240 - f * 300 / d])  # up: smaller y
    np.testing.assert_allclose(pixels[3], [320 + f * 100 / (d - 500), 240])  # nearer: larger


def test_sampled_cameras_are_rotations_looking_at_the_performer():
    cameras = sample_cameras(500, np.random.default_rng(2))
    gram = cameras.rotation @ np.swapaxes(cameras.rotation, 1, 2)
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3), gram.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(cameras.rotation), 1.0)
    centre = project(np.zeros((500, 1, 3)), cameras)[:, 0]
    assert (np.abs(centre - [IMAGE_WIDTH / 2, IMAGE_HEIGHT / 2]) < 80).all()


def test_the_performers_left_arm_appears_on_the_images_right():
    rng = np.random.default_rng(3)
    n = 400
    angles = sample_poses(sample_behaviours(n, rng), rng)
    states = observe(angles, sample_bodies(n, rng), sample_cameras(n, rng), rng)
    column = {name: j for j, name in enumerate(STATE_NAMES)}
    assert (states[:, column["state.LShoulder_x"]] > states[:, column["state.RShoulder_x"]]).all()


def test_keypoint_noise_is_a_few_pixels_with_rare_larger_jitter():
    clean = np.zeros((20000, 6, 2))
    error = np.abs(keypoint_noise(clean, np.random.default_rng(4)))
    wrist_median = np.median(error[:, 4:])
    assert wrist_median == pytest.approx(0.674 * KEYPOINT_NOISE_PX["Wrist"], rel=0.1)
    assert 0.001 < (error > 25).mean() < 0.01


def test_a_left_right_swap_exchanges_every_keypoint_with_its_twin():
    states = np.arange(24, dtype=float).reshape(2, 12)
    swapped = swap_sides(states).reshape(2, 6, 2)
    for k, name in enumerate(STATE_KEYPOINTS):
        twin = STATE_KEYPOINTS[OTHER_SIDE[k]]
        assert {name[0], twin[0]} == {"L", "R"} and name[1:] == twin[1:]
        np.testing.assert_array_equal(swapped[:, k], states.reshape(2, 6, 2)[:, OTHER_SIDE[k]])
    np.testing.assert_array_equal(swap_sides(swap_sides(states)), states)


def test_one_body_per_performer_can_be_shared_by_many_captures():
    body = sample_bodies(3, np.random.default_rng(5))
    many = body.take(np.array([0, 0, 2]))
    assert isinstance(many, Body)
    np.testing.assert_array_equal(many.upper_arm, body.upper_arm[[0, 0, 2]])


# --- generator --------------------------------------------------------------------------------

def test_kinesthetic_error_has_the_demonstrators_size_and_episode_correlation():
    rng = np.random.default_rng(6)
    truth = np.tile(HARDWARE_LIMITS.mean(axis=1), (20000, 1))
    episode = np.repeat(np.arange(10000), 2)
    error = kinesthetic_actions(truth, np.full(20000, 0.05), episode, rng) - truth
    assert error.std() == pytest.approx(0.05, rel=0.03)
    pairs = error.reshape(10000, 2, 8)
    correlation = np.corrcoef(pairs[:, 0].ravel(), pairs[:, 1].ravel())[0, 1]
    assert correlation == pytest.approx(SHARED_ERROR_SHARE, abs=0.03)


def test_misleading_order_takes_one_capture_per_episode_before_a_second():
    episode = np.repeat(np.arange(50), 8)
    order = misleading_order(episode, np.random.default_rng(7))
    np.testing.assert_array_equal(np.sort(order), np.arange(400))
    for start in range(0, 400, 50):
        assert len(np.unique(episode[order[start:start + 50]])) == 50


def test_misleading_actions_are_far_from_the_truth_and_in_the_limits():
    rng = np.random.default_rng(8)
    behaviour = sample_behaviours(2000, rng)
    truth = sample_poses(behaviour, rng)
    wrong = misleading_actions(truth, behaviour, np.full(2000, 0.1), rng)
    assert (np.linalg.norm(wrong - truth, axis=1) >= MIN_MISLEADING_DISTANCE).all()
    assert in_limits(wrong)


def test_an_unreachable_misleading_distance_is_reported():
    rng = np.random.default_rng(9)
    truth = sample_poses(np.zeros(3, dtype=int), rng)
    with pytest.raises(DemoscrubError, match="smaller minimum distance"):
        misleading_actions(truth, np.zeros(3, dtype=int), np.full(3, 0.1), rng, min_distance=50.0)


@pytest.mark.parametrize("regime", ["iid", "sessions"])
def test_sets_have_the_requested_sizes_and_columns(small, regime):
    bench = small[regime]
    assert (len(bench.clean), len(bench.reference), len(bench.test)) == (
        SMALL_SIZES.train, SMALL_SIZES.reference, SMALL_SIZES.test)
    assert sorted(bench.corrupted) == sorted(bench.labels) == list(MISLEADING_SHARES)
    for demos in (bench.clean, bench.reference, bench.test, *bench.corrupted.values()):
        assert demos.state_names == list(STATE_NAMES)
        assert demos.action_names == list(ACTION_NAMES)
        assert demos.ids is not None and demos.episodes is not None
        assert in_limits(demos.actions)


def test_the_paper_sizes_are_the_default():
    bench = generate_benchmark("sessions", seed=1)
    assert (len(bench.clean), len(bench.reference), len(bench.test)) == (7200, 2292, 2214)
    assert int(bench.labels[0.08]["misleading"].sum()) == 576


@pytest.mark.parametrize("regime", ["iid", "sessions"])
def test_labels_agree_with_the_data(small, regime):
    bench = small[regime]
    for share, demos in bench.corrupted.items():
        labels = bench.labels[share]
        np.testing.assert_array_equal(labels["id"], demos.ids)
        misleading = labels["misleading"].to_numpy() == 1
        assert misleading.sum() == round(share * SMALL_SIZES.train)
        np.testing.assert_allclose(labels["angle_error"],
                                   np.linalg.norm(demos.actions - bench.truth, axis=1))
        assert (labels["angle_error"][misleading] >= MIN_MISLEADING_DISTANCE).all()
        np.testing.assert_array_equal(demos.states, bench.clean.states)
        np.testing.assert_array_equal(demos.actions[~misleading], bench.clean.actions[~misleading])


def test_ordinary_demonstrators_err_more_than_the_teacher_but_far_less_than_misleading(small):
    labels = small["iid"].labels[0.32]
    normal = labels["angle_error"][labels["misleading"] == 0]
    assert 0.1 < normal.median() < 0.4 < MIN_MISLEADING_DISTANCE


def test_misleading_sets_are_nested(small):
    bench = small["sessions"]
    for smaller, larger in zip(MISLEADING_SHARES, MISLEADING_SHARES[1:], strict=False):
        inner = bench.labels[smaller]["misleading"].to_numpy() == 1
        assert (bench.labels[larger]["misleading"].to_numpy()[inner] == 1).all()
        np.testing.assert_array_equal(bench.corrupted[smaller].actions[inner],
                                      bench.corrupted[larger].actions[inner])


def test_a_seed_reproduces_the_benchmark_and_other_seeds_differ(small):
    again = generate_benchmark("sessions", small=True, seed=0)
    pd.testing.assert_frame_equal(again.corrupted[0.16].to_frame(),
                                  small["sessions"].corrupted[0.16].to_frame())
    pd.testing.assert_frame_equal(again.test.to_frame(), small["sessions"].test.to_frame())
    other = generate_benchmark("sessions", small=True, seed=1)
    assert not np.allclose(other.clean.states, again.clean.states)


@pytest.mark.parametrize("regime", ["iid", "sessions"])
def test_keypoints_fall_inside_the_image(small, regime):
    states = small[regime].clean.states
    inside = ((states[:, ::2] >= 0) & (states[:, ::2] < IMAGE_WIDTH)
              & (states[:, 1::2] >= 0) & (states[:, 1::2] < IMAGE_HEIGHT))
    assert inside.mean() > 0.99


def test_sessions_record_episodes_of_consecutive_frames_by_separate_performers(small):
    bench = small["sessions"]
    _, counts = np.unique(bench.clean.episodes, return_counts=True)
    assert (counts[:-1] == FRAMES_PER_EPISODE).all()
    performers = {name: set(demos.extra["performer"]) for name, demos in
                  (("train", bench.clean), ("reference", bench.reference), ("test", bench.test))}
    assert len(performers["train"]) == SMALL_SIZES.train_performers
    assert not performers["train"] & performers["reference"]
    assert not performers["train"] & performers["test"]
    assert not performers["reference"] & performers["test"]
    frame = bench.clean.to_frame()
    assert (frame.groupby("episode")[["behaviour", "performer"]].nunique() == 1).all().all()


def test_sessions_frames_are_near_duplicates_within_an_episode(small):
    demos = small["sessions"].clean
    same = demos.episodes[1:] == demos.episodes[:-1]
    step = np.linalg.norm(np.diff(small["sessions"].truth, axis=0), axis=1)
    other = np.linalg.norm(small["iid"].truth[1:] - small["iid"].truth[:-1], axis=1)
    assert np.median(step[same]) < 0.25 * np.median(other)


def test_sessions_misleading_captures_are_single_frames_of_clean_episodes(small):
    bench = small["sessions"]
    for share in (s for s in MISLEADING_SHARES if s * FRAMES_PER_EPISODE <= 1):
        misleading = bench.labels[share]["misleading"].to_numpy() == 1
        _, per_episode = np.unique(bench.clean.episodes[misleading], return_counts=True)
        assert (per_episode == 1).all()


def test_the_task_is_neither_trivial_nor_impossible(small):
    """A nearest-neighbour policy on shoulder-normalised keypoints reaches an informative PCR,
    and misleading demonstrations lower it."""

    def features(states):
        points = states.reshape(len(states), 6, 2)
        centre = points[:, :2].mean(axis=1, keepdims=True)
        width = np.linalg.norm(points[:, 0] - points[:, 1], axis=1)[:, None, None]
        return ((points - centre) / width).reshape(len(states), -1)

    def pcr(train):
        policy = KNeighborsRegressor(10, weights="distance")
        policy.fit(features(train.states), train.actions)
        predicted = policy.predict(features(bench.test.states))
        return (np.linalg.norm(predicted - bench.test.actions, axis=1) < 0.5).mean()

    bench = small["iid"]
    clean = pcr(bench.clean)
    assert 0.3 < clean < 0.95
    assert pcr(bench.corrupted[0.32]) < clean - 0.15


def test_unknown_regime_is_a_user_error():
    with pytest.raises(DemoscrubError, match="regime 'video'"):
        generate_benchmark("video")


def test_written_files_read_back_as_the_same_sets(small, tmp_path):
    bench = small["sessions"]
    paths = write_benchmark(bench, tmp_path)
    names = {p.name for p in paths}
    assert {"train_clean.csv", "train_02.csv", "train_32.csv", "labels_08.csv", "reference.csv",
            "test.csv", "benchmark.json", "README.md"} <= names
    assert all(p.exists() for p in paths)
    assert not list(tmp_path.glob(".*"))
    back = read_demoset(tmp_path / "train_16.csv")
    np.testing.assert_allclose(back.actions, bench.corrupted[0.16].actions)
    np.testing.assert_array_equal(back.episodes, bench.clean.episodes)
    labels = pd.read_csv(tmp_path / "labels_16.csv", keep_default_na=False)
    assert list(labels.columns) == ["id", "misleading", "kind", "angle_error", "state_error"]
    pd.testing.assert_frame_equal(labels, bench.labels[0.16], check_dtype=False)
    meta = json.loads((tmp_path / "benchmark.json").read_text())
    assert meta["misleading_counts"]["16"] == int(labels["misleading"].sum())
    assert meta["errors"] == ["glitch"]
    assert meta["misleading_counts_by_kind"]["16"] == {"glitch": int(labels["misleading"].sum())}
    assert "`glitch`" in (tmp_path / "README.md").read_text()


# --- error kinds ------------------------------------------------------------------------------

#: Digest of the small benchmarks of seed 0 as generated before the error kinds existed
#: (floats rounded to 6 decimals, so that the last bits of a platform's libm do not count).
DEFAULT_DIGESTS = {"iid": "3905fa917042ebc4", "sessions": "9c38341b30aaba54"}
STATE_KINDS = ("swap", "snap")
#: Every error kind in every regime it exists in, and the mix of all of them.
KIND_CASES = [(regime, (kind,)) for regime in REGIMES for kind in ERROR_KINDS
              if not (regime == "iid" and kind == "lag")] + [
    ("iid", tuple(k for k in ERROR_KINDS if k != "lag")), ("sessions", ERROR_KINDS)]


def digest(bench):
    h = hashlib.sha256()

    def add(values):
        values = np.asarray(values)
        if values.dtype.kind == "f":
            values = np.round(values, 6) + 0.0
        elif values.dtype.kind in "US":
            values = np.char.encode(values.astype(str))
        h.update(np.ascontiguousarray(values).tobytes())

    for demos in (bench.clean, *(bench.corrupted[s] for s in MISLEADING_SHARES), bench.reference,
                  bench.test):
        add(demos.states)
        add(demos.actions)
        add(demos.ids)
        add(demos.episodes)
    for share in MISLEADING_SHARES:
        add(bench.labels[share]["misleading"].to_numpy(np.int64))
        add(bench.labels[share]["angle_error"].to_numpy())
    add(bench.truth)
    return h.hexdigest()[:16]


@pytest.mark.parametrize("regime", DEFAULT_REGIMES)
def test_the_default_benchmark_is_the_one_from_before_the_error_kinds(small, regime):
    assert digest(small[regime]) == DEFAULT_DIGESTS[regime]
    assert small[regime].errors == ("glitch",)
    glitch = generated(regime, ("glitch",))
    for share in MISLEADING_SHARES:
        pd.testing.assert_frame_equal(glitch.labels[share], small[regime].labels[share])


def corrupted_rows(bench, share):
    labels = bench.labels[share]
    return labels["misleading"].to_numpy() == 1, labels["kind"].to_numpy()


@pytest.mark.parametrize(("regime", "errors"), KIND_CASES)
def test_each_kind_changes_exactly_the_rows_its_labels_name(regime, errors):
    bench = generated(regime, errors)
    for share in MISLEADING_SHARES:
        demos, labels = bench.corrupted[share], bench.labels[share]
        misleading, kind = corrupted_rows(bench, share)
        asked = round(share * SMALL_SIZES.train)
        assert asked <= misleading.sum() < asked + FRAMES_PER_EPISODE
        assert set(kind[misleading]) <= set(errors) and set(kind[~misleading]) == {""}
        np.testing.assert_array_equal(demos.states[~misleading], bench.clean.states[~misleading])
        np.testing.assert_array_equal(demos.actions[~misleading],
                                      bench.clean.actions[~misleading])
        state_kind = np.isin(kind, STATE_KINDS)
        action_kind = misleading & ~state_kind
        np.testing.assert_array_equal(demos.actions[state_kind], bench.clean.actions[state_kind])
        np.testing.assert_array_equal(demos.states[action_kind], bench.clean.states[action_kind])
        assert (demos.actions[action_kind] != bench.clean.actions[action_kind]).any(axis=1).all()
        assert (demos.states[state_kind] != bench.clean.states[state_kind]).any(axis=1).all()
        np.testing.assert_allclose(labels["angle_error"],
                                   np.linalg.norm(demos.actions - bench.truth, axis=1))
        np.testing.assert_allclose(labels["state_error"],
                                   np.linalg.norm(demos.states - bench.clean.states, axis=1))
        assert in_limits(demos.actions)


@pytest.mark.parametrize(("regime", "errors"), KIND_CASES)
def test_every_kind_keeps_the_sets_nested_with_the_same_corruption(regime, errors):
    bench = generated(regime, errors)
    for smaller, larger in zip(MISLEADING_SHARES, MISLEADING_SHARES[1:], strict=False):
        inner, kind = corrupted_rows(bench, smaller)
        outer, outer_kind = corrupted_rows(bench, larger)
        assert outer[inner].all()
        np.testing.assert_array_equal(outer_kind[inner], kind[inner])
        for field in ("states", "actions"):
            np.testing.assert_array_equal(getattr(bench.corrupted[smaller], field)[inner],
                                          getattr(bench.corrupted[larger], field)[inner])


@pytest.mark.parametrize("regime", REGIMES)
def test_glitches_and_wrong_behaviours_record_another_behaviour_far_from_the_truth(regime):
    for kind in ("glitch", "wrong-behaviour"):
        labels = generated(regime, (kind,)).labels[0.32]
        misleading = labels["misleading"] == 1
        assert (labels["angle_error"][misleading] >= MIN_MISLEADING_DISTANCE).all()


def runs(rows):
    """Lengths of the runs of consecutive integers in sorted ``rows``."""
    breaks = np.flatnonzero(np.diff(rows) != 1) + 1
    return np.diff(np.concatenate([[0], breaks, [len(rows)]]))


@pytest.mark.parametrize("kind", ["wrong-behaviour", "mirror", "lag"])
def test_run_kinds_corrupt_runs_of_consecutive_frames_of_an_episode(kind):
    bench = generated("sessions", (kind,))
    # Up to one run per episode at the smallest shares: each episode's rows are one run.
    for share in MISLEADING_SHARES[:2]:
        misleading, _ = corrupted_rows(bench, share)
        for episode in np.unique(bench.clean.episodes[misleading]):
            rows = np.flatnonzero(misleading & (bench.clean.episodes == episode))
            assert len(runs(rows)) == 1 and len(rows) <= RUN_FRAMES[1]
    misleading, _ = corrupted_rows(bench, 0.32)
    assert np.median(runs(np.flatnonzero(misleading))) >= RUN_FRAMES[0]


def test_a_wrong_behaviour_run_holds_one_pose():
    bench = generated("sessions", ("wrong-behaviour",))
    misleading, _ = corrupted_rows(bench, 0.02)
    episodes = bench.clean.episodes
    actions, truth = bench.corrupted[0.02].actions, bench.truth
    for episode in np.unique(episodes[misleading]):
        rows = np.flatnonzero(misleading & (episodes == episode))
        spread = np.linalg.norm(actions[rows] - actions[rows].mean(0), axis=1)
        assert spread.max() < 0.5 * np.linalg.norm(actions[rows] - truth[rows], axis=1).min()


@pytest.mark.parametrize("regime", REGIMES)
def test_mirror_records_the_mirror_image_of_the_clean_action(regime):
    bench = generated(regime, ("mirror",))
    misleading, _ = corrupted_rows(bench, 0.32)
    np.testing.assert_array_equal(bench.corrupted[0.32].actions[misleading],
                                  mirror_angles(bench.clean.actions[misleading]))


def test_lag_records_the_clean_action_of_a_later_frame_of_the_same_episode():
    bench = generated("sessions", ("lag",))
    misleading, _ = corrupted_rows(bench, 0.32)
    clean, episodes = bench.clean.actions, bench.clean.episodes
    for row in np.flatnonzero(misleading):
        later = [row + d for d in range(LAG_FRAMES[0], LAG_FRAMES[1] + 1)
                 if episodes[row + d] == episodes[row]
                 and np.array_equal(bench.corrupted[0.32].actions[row], clean[row + d])]
        assert later, f"row {row} records no later frame's action"


def test_lag_needs_the_sessions_regime():
    with pytest.raises(DemoscrubError, match="'lag' needs the sessions regime: in 'iid' every"):
        generate_benchmark("iid", small=True, errors=("glitch", "lag"))


@pytest.mark.parametrize("regime", REGIMES)
def test_careless_operators_record_whole_episodes_with_large_errors(regime):
    bench = generated(regime, ("careless",))
    misleading, _ = corrupted_rows(bench, 0.32)
    frame = pd.DataFrame({"episode": bench.clean.episodes, "misleading": misleading})
    assert (frame.groupby("episode")["misleading"].nunique() == 1).all()
    error = bench.corrupted[0.32].actions[misleading] - bench.truth[misleading]
    assert 0.8 * CARELESS_ERROR_STD < error.std() <= CARELESS_ERROR_STD


def offset_of(bench, share, rows):
    """The change from the clean actions that ``rows`` share on every joint, away from the
    limits (where the robot stops short of it)."""
    actions = bench.corrupted[share].actions[rows]
    change = actions - bench.clean.actions[rows]
    at_limit = (np.isclose(actions, HARDWARE_LIMITS[:, 0])
                | np.isclose(actions, HARDWARE_LIMITS[:, 1]))
    offset = np.nanmedian(np.where(at_limit, np.nan, change), axis=0)
    np.testing.assert_allclose(change[~at_limit], np.broadcast_to(offset, change.shape)[~at_limit],
                               atol=1e-12)
    return offset


def test_an_offset_demonstrator_shifts_whole_episodes_of_one_performer_on_a_few_joints():
    bench = generated("sessions", ("offset",))
    performer = bench.clean.extra["performer"].to_numpy()
    for share in MISLEADING_SHARES:
        misleading, _ = corrupted_rows(bench, share)
        frame = pd.DataFrame({"episode": bench.clean.episodes, "misleading": misleading})
        assert (frame.groupby("episode")["misleading"].nunique() == 1).all()
        if share <= 0.16:
            assert len(set(performer[misleading])) == 1
        for who in set(performer[misleading]):
            offset = offset_of(bench, share, misleading & (performer == who))
            moved = np.flatnonzero(offset)
            assert OFFSET_JOINTS[0] <= len(moved) <= OFFSET_JOINTS[1]
            np.testing.assert_allclose(np.abs(offset[moved]), OFFSET_RAD)


def test_in_iid_one_offset_demonstrator_records_scattered_demonstrations():
    bench = generated("iid", ("offset",))
    misleading, _ = corrupted_rows(bench, 0.32)
    moved = np.flatnonzero(offset_of(bench, 0.32, misleading))
    assert OFFSET_JOINTS[0] <= len(moved) <= OFFSET_JOINTS[1]


@pytest.mark.parametrize("regime", REGIMES)
def test_a_swap_exchanges_left_and_right_in_the_state_and_keeps_the_action(regime):
    bench = generated(regime, ("swap",))
    demos = bench.corrupted[0.32]
    misleading, _ = corrupted_rows(bench, 0.32)
    np.testing.assert_array_equal(demos.states[misleading],
                                  swap_sides(bench.clean.states[misleading]))
    np.testing.assert_array_equal(demos.actions, bench.clean.actions)
    column = {name: j for j, name in enumerate(STATE_NAMES)}
    left, right = column["state.LShoulder_x"], column["state.RShoulder_x"]
    assert (demos.states[misleading, left] < demos.states[misleading, right]).all()


@pytest.mark.parametrize("regime", REGIMES)
def test_a_snap_moves_one_elbow_or_wrist_onto_the_other_arms(regime):
    bench = generated(regime, ("snap",))
    demos = bench.corrupted[0.32]
    misleading, _ = corrupted_rows(bench, 0.32)
    np.testing.assert_array_equal(demos.actions, bench.clean.actions)
    before = bench.clean.states[misleading].reshape(-1, 6, 2)
    after = demos.states[misleading].reshape(-1, 6, 2)
    moved = (before != after).any(axis=2)
    assert (moved.sum(axis=1) == 1).all()
    keypoint = moved.argmax(axis=1)
    assert set(keypoint) <= set(SNAP_KEYPOINTS)
    rows = np.arange(len(keypoint))
    twin = after[rows, np.asarray(OTHER_SIDE)[keypoint]]
    assert (np.linalg.norm(after[rows, keypoint] - twin, axis=1)
            < 5 * KEYPOINT_NOISE_PX["Wrist"]).all()
    assert (bench.labels[0.32]["state_error"][misleading] > 10).all()


@pytest.mark.parametrize(("regime", "errors"), KIND_CASES[-2:])
def test_mixed_kinds_share_the_misleading_rows_about_equally(regime, errors):
    bench = generated(regime, errors)
    for share in MISLEADING_SHARES:
        misleading, kind = corrupted_rows(bench, share)
        counts = pd.Series(kind[misleading]).value_counts().reindex(list(errors), fill_value=0)
        assert counts.max() - counts.min() <= FRAMES_PER_EPISODE, counts.to_dict()


def test_error_kinds_are_seeded():
    again = generate_benchmark("sessions", small=True, seed=0, errors=ERROR_KINDS)
    first = generated("sessions", ERROR_KINDS)
    for share in MISLEADING_SHARES:
        pd.testing.assert_frame_equal(again.labels[share], first.labels[share])
        pd.testing.assert_frame_equal(again.corrupted[share].to_frame(),
                                      first.corrupted[share].to_frame())
    other = generate_benchmark("sessions", small=True, seed=1, errors=ERROR_KINDS)
    assert not (other.labels[0.08]["kind"] == first.labels[0.08]["kind"]).all()


def test_the_order_and_repetition_of_kinds_do_not_matter():
    bench = generate_benchmark("sessions", small=True, errors=("swap", "lag", "swap"))
    assert bench.errors == ("lag", "swap")
    pd.testing.assert_frame_equal(bench.labels[0.16],
                                  generate_benchmark("sessions", small=True,
                                                     errors=("lag", "swap")).labels[0.16])


def test_an_unknown_error_kind_is_a_user_error_listing_the_kinds():
    with pytest.raises(DemoscrubError, match="unknown error kind 'typo'; expected one or more of "
                       + ", ".join(ERROR_KINDS)):
        generate_benchmark("sessions", small=True, errors=("mirror", "typo"))
    with pytest.raises(DemoscrubError, match="no error kind"):
        generate_benchmark("sessions", small=True, errors=())


# --- command line -----------------------------------------------------------------------------

def test_command_writes_one_folder_per_regime(tmp_path):
    result = CliRunner().invoke(
        benchmark, ["nao-imitation", "--out", str(tmp_path), "--small", "--seed", "3", "-q"]
    )
    assert result.exit_code == 0, result.output
    for regime in ("iid", "sessions"):
        assert (tmp_path / regime / "train_clean.csv").exists()
        assert json.loads((tmp_path / regime / "benchmark.json").read_text())["seed"] == 3


def test_a_failure_in_the_second_regime_leaves_no_file_of_the_first(tmp_path, monkeypatch):
    # Every regime's folder lands or none does; a rerun's older files are kept as they were.
    (tmp_path / "iid").mkdir()
    (tmp_path / "iid" / "train_clean.csv").write_text("older\n")
    original, calls = generator.write_demoset, []

    def failing(demos, path):
        calls.append(path)
        if len(calls) > len(generator.MISLEADING_SHARES) + 3:  # into the second regime
            raise OSError(28, "No space left on device")
        original(demos, path)

    monkeypatch.setattr(generator, "write_demoset", failing)
    result = CliRunner().invoke(benchmark, ["nao-imitation", "--out", str(tmp_path), "--small",
                                            "-q"])
    assert isinstance(result.exception, OSError)
    assert len(calls) == len(generator.MISLEADING_SHARES) + 4
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*")) == [
        "iid", "iid/train_clean.csv"]
    assert (tmp_path / "iid" / "train_clean.csv").read_text() == "older\n"


def test_command_rejects_a_file_as_output_folder(tmp_path):
    target = tmp_path / "taken"
    target.write_text("")
    result = CliRunner().invoke(benchmark, ["nao-imitation", "--out", str(target), "--small", "-q"])
    assert isinstance(result.exception, DemoscrubError)
    assert "not a folder" in str(result.exception)


def test_command_mixes_the_error_kinds_it_is_given(tmp_path):
    result = CliRunner().invoke(benchmark, [
        "nao-imitation", "--out", str(tmp_path), "--small", "--regime", "sessions",
        "--errors", "lag, mirror,swap", "-q"])
    assert result.exit_code == 0, result.output
    labels = pd.read_csv(tmp_path / "sessions" / "labels_32.csv", keep_default_na=False)
    assert set(labels["kind"]) == {"", "lag", "mirror", "swap"}
    meta = json.loads((tmp_path / "sessions" / "benchmark.json").read_text())
    assert meta["errors"] == ["mirror", "lag", "swap"]
    assert sum(meta["misleading_counts_by_kind"]["32"].values()) == meta["misleading_counts"]["32"]
    readme = (tmp_path / "sessions" / "README.md").read_text()
    assert "`lag`" in readme and "`glitch`" not in readme


@pytest.mark.parametrize(("errors", "message"), [
    ("mirror,typo", "--errors: unknown error kind 'typo'; expected one or more of glitch, "),
    ("lag", "--errors: error kind 'lag' needs the sessions regime: in 'iid' every"),
])
def test_command_rejects_bad_error_kinds_before_writing(tmp_path, errors, message):
    result = CliRunner().invoke(benchmark, ["nao-imitation", "--out", str(tmp_path / "b"),
                                            "--small", "--errors", errors, "-q"])
    assert isinstance(result.exception, DemoscrubError)
    assert str(result.exception).startswith(message)
    assert "\n" not in str(result.exception)
    assert not (tmp_path / "b").exists()
