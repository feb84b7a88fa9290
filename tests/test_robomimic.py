"""robomimic HDF5: reading demos and filter keys, refusing images, writing a new filter key."""

import hashlib
from pathlib import Path

import h5py
import numpy as np
import pytest

from demoscrub.data.robomimic import (
    demo_order,
    list_masks,
    read_robomimic,
    write_robomimic_mask,
)
from demoscrub.errors import DemoscrubError

DEMOS = {"demo_0": 3, "demo_1": 4, "demo_2": 2, "demo_10": 5}


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def demo_arrays(demo: str, length: int) -> dict[str, np.ndarray]:
    """Known contents: every value encodes its demo, step and column."""
    k = int(demo.split("_")[1])
    steps = np.arange(length)[:, None]
    return {
        "robot0_eef_pos": 100 * k + 10 * steps + np.arange(3),
        "robot0_gripper_qpos": -(100 * k + 10 * steps + np.arange(2)),
        "actions": 1000 + 100 * k + 10 * steps + np.arange(7),
    }


@pytest.fixture
def robomimic_file(tmp_path: Path) -> Path:
    """A robomimic-layout file as robomimic's own scripts write it (demos, obs, masks as bytes)."""
    path = tmp_path / "low_dim.hdf5"
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["total"] = sum(DEMOS.values())
        for demo, length in DEMOS.items():
            arrays = demo_arrays(demo, length)
            group = data.create_group(demo)
            group.attrs["num_samples"] = length
            group.create_dataset("actions", data=arrays["actions"].astype(np.float64))
            obs = group.create_group("obs")
            obs.create_dataset("robot0_eef_pos", data=arrays["robot0_eef_pos"].astype(np.float32))
            obs.create_dataset("robot0_gripper_qpos", data=arrays["robot0_gripper_qpos"])
            obs.create_dataset("agentview_image", data=np.zeros((length, 8, 8, 3), np.uint8))
        f["mask/better"] = np.array(["demo_0", "demo_10"], dtype="S")
        f["mask/worse_okay"] = np.array(["demo_1", "demo_2"], dtype="S")
    return path


def test_reads_chosen_keys_in_order_with_episode_labels(robomimic_file):
    ds = read_robomimic(robomimic_file, "robot0_gripper_qpos,robot0_eef_pos")
    order = ["demo_0", "demo_1", "demo_2", "demo_10"]
    expected_states = np.vstack(
        [
            np.hstack(
                [demo_arrays(d, DEMOS[d])[k] for k in ("robot0_gripper_qpos", "robot0_eef_pos")]
            )
            for d in order
        ]
    )
    np.testing.assert_array_equal(ds.states, expected_states)
    np.testing.assert_array_equal(
        ds.actions, np.vstack([demo_arrays(d, DEMOS[d])["actions"] for d in order])
    )
    assert ds.state_names[:3] == [
        "state.robot0_gripper_qpos[0]",
        "state.robot0_gripper_qpos[1]",
        "state.robot0_eef_pos[0]",
    ]
    assert ds.action_names == [f"action[{i}]" for i in range(7)]
    assert list(ds.episodes) == [d for d in order for _ in range(DEMOS[d])]
    assert ds.ids[0] == "demo_0:0" and ds.ids[-1] == "demo_10:4"


def test_demo_order_is_numeric():
    assert sorted(["demo_10", "demo_2", "demo_1"], key=demo_order) == [
        "demo_1",
        "demo_2",
        "demo_10",
    ]


def test_mask_selects_its_demos(robomimic_file):
    ds = read_robomimic(robomimic_file, ["robot0_eef_pos"], mask="better")
    assert sorted(set(ds.episodes)) == ["demo_0", "demo_10"]
    assert len(ds) == DEMOS["demo_0"] + DEMOS["demo_10"]
    assert "mask/better" in ds.source


def test_demo_list_selects_demos(robomimic_file):
    ds = read_robomimic(robomimic_file, ["robot0_eef_pos"], demos=["demo_2"])
    np.testing.assert_array_equal(ds.states, demo_arrays("demo_2", 2)["robot0_eef_pos"])


def test_image_observations_are_refused_naming_the_key(robomimic_file):
    with pytest.raises(DemoscrubError, match="'agentview_image' holds images") as info:
        read_robomimic(robomimic_file, "robot0_eef_pos,agentview_image")
    assert "robot0_gripper_qpos" in str(info.value)  # it lists what can be used


def test_missing_key_is_named_with_the_keys_that_exist(robomimic_file):
    with pytest.raises(DemoscrubError, match="no key 'joint_pos'.*robot0_eef_pos"):
        read_robomimic(robomimic_file, "joint_pos")


def test_no_keys_lists_low_dimensional_keys(robomimic_file):
    with pytest.raises(DemoscrubError, match="choose observation keys") as info:
        read_robomimic(robomimic_file, None)
    assert "robot0_eef_pos" in str(info.value) and "agentview_image" not in str(info.value)


def test_missing_mask_lists_the_masks(robomimic_file):
    with pytest.raises(DemoscrubError, match="no filter key 'mask/good'.*better, worse_okay"):
        read_robomimic(robomimic_file, "robot0_eef_pos", mask="good")


def test_mask_naming_an_absent_demo_is_refused(robomimic_file):
    with h5py.File(robomimic_file, "r+") as f:
        f["mask/broken"] = np.array(["demo_0", "demo_7"], dtype="S")
    with pytest.raises(DemoscrubError, match="demo_7"):
        read_robomimic(robomimic_file, "robot0_eef_pos", mask="broken")


def test_not_hdf5_is_refused(tmp_path):
    path = tmp_path / "x.hdf5"
    path.write_text("not hdf5")
    with pytest.raises(DemoscrubError, match="cannot be read as HDF5"):
        read_robomimic(path, "a")


def test_a_truncated_file_is_refused_in_one_line_naming_it(robomimic_file, tmp_path):
    cut = tmp_path / "cut.hdf5"
    cut.write_bytes(robomimic_file.read_bytes()[:3000])
    with pytest.raises(DemoscrubError, match=r"cut\.hdf5: cannot be read as HDF5: ") as info:
        read_robomimic(cut, "robot0_eef_pos")
    assert "\n" not in str(info.value)


def replaced(path: Path, name: str, value) -> Path:
    with h5py.File(path, "r+") as f:
        del f[name]
        if isinstance(value, str):
            f.create_group(name)
        else:
            f[name] = value
    return path


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("data/demo_1/obs", np.zeros(4), "data/demo_1 has no 'obs' group"),
        ("data/demo_1/obs/robot0_eef_pos", "group", "data/demo_1/obs has no key 'robot0_eef_pos'"),
        ("data/demo_1/actions", "group", "data/demo_1 has no 'actions'"),
        ("data/demo_1/actions", np.float64(3.0), "demo_1/actions: a single value"),
        ("data/demo_1/actions", np.array([b"up", b"up"]), "demo_1/actions: values of type |S2"),
        ("data/demo_1/actions", np.ones((4, 2), complex), "values of type complex128"),
        ("data/demo_1/actions", np.zeros((3, 7)), r"different lengths \[3, 4\]"),
        ("data/demo_2/actions", np.zeros((2, 6)), "demo_2: has 5 state and 6 action columns"),
        ("mask/worse_okay", np.array([1, 2]), "'mask/worse_okay' holds int64 values"),
        ("mask/worse_okay", "group", "'mask/worse_okay' holds a group"),
        ("mask/worse_okay", np.array([b"demo_0", b"\xff"]), "a demo name is not UTF-8"),
        ("mask/worse_okay", np.array([], dtype="S1"), "'mask/worse_okay' names no demos"),
    ],
)
def test_odd_datasets_are_refused_naming_the_place(robomimic_file, name, value, message):
    replaced(robomimic_file, name, value)
    with pytest.raises(DemoscrubError, match=message) as info:
        read_robomimic(robomimic_file, "robot0_eef_pos,robot0_gripper_qpos", mask="worse_okay")
    assert str(robomimic_file) in str(info.value)


def test_names_read_from_the_file_keep_the_message_on_one_line(robomimic_file):
    with h5py.File(robomimic_file, "r+") as f:
        f["data/demo_0"].move("actions", "act\nions")
    with pytest.raises(DemoscrubError, match="no 'actions'; it holds: 'act\\\\nions', obs") as info:
        read_robomimic(robomimic_file, "robot0_eef_pos")
    assert "\n" not in str(info.value)
    with h5py.File(robomimic_file, "r+") as f:
        f["data"].move("demo_0", "demo\n0")
    with pytest.raises(DemoscrubError, match="demo name 'demo\\\\n0' holds control characters"):
        read_robomimic(robomimic_file, "robot0_eef_pos")


def test_new_mask_goes_to_a_copy_and_the_original_is_unchanged(robomimic_file, tmp_path):
    before = sha256(robomimic_file)
    out = tmp_path / "out" / "cleaned.hdf5"
    written = write_robomimic_mask(robomimic_file, out, "demoscrub", ["demo_10", "demo_1"])
    assert written == out
    assert sha256(robomimic_file) == before
    masks = list_masks(out)
    assert masks["demoscrub"] == ["demo_1", "demo_10"]
    assert masks["better"] == ["demo_0", "demo_10"]  # existing keys kept
    with h5py.File(out, "r") as f:
        assert f["mask/demoscrub"].dtype.kind == "S"  # bytes, as robomimic stores them
    cleaned = read_robomimic(out, "robot0_eef_pos", mask="demoscrub")
    original = read_robomimic(robomimic_file, "robot0_eef_pos", demos=["demo_1", "demo_10"])
    np.testing.assert_array_equal(cleaned.states, original.states)
    assert list(tmp_path.joinpath("out").iterdir()) == [out]  # no temporary file left behind


def test_existing_mask_is_refused_unless_overwrite(robomimic_file, tmp_path):
    out = tmp_path / "cleaned.hdf5"
    with pytest.raises(DemoscrubError, match="'mask/better' exists"):
        write_robomimic_mask(robomimic_file, out, "better", ["demo_1"])
    assert not out.exists()
    write_robomimic_mask(robomimic_file, out, "better", ["demo_1"], overwrite=True)
    assert list_masks(out)["better"] == ["demo_1"]


def test_in_place_only_when_asked(robomimic_file, tmp_path):
    with pytest.raises(DemoscrubError, match="in-place"):
        write_robomimic_mask(robomimic_file, robomimic_file, "demoscrub", ["demo_0"])
    with pytest.raises(DemoscrubError, match="in-place"):
        write_robomimic_mask(robomimic_file, None, "demoscrub", ["demo_0"])
    before = read_robomimic(robomimic_file, "robot0_eef_pos")
    write_robomimic_mask(robomimic_file, None, "demoscrub", ["demo_0", "demo_2"], in_place=True)
    assert list_masks(robomimic_file)["demoscrub"] == ["demo_0", "demo_2"]
    after = read_robomimic(robomimic_file, "robot0_eef_pos")
    np.testing.assert_array_equal(after.states, before.states)


def test_unknown_or_no_kept_demos_are_refused(robomimic_file, tmp_path):
    out = tmp_path / "cleaned.hdf5"
    with pytest.raises(DemoscrubError, match="demo_99"):
        write_robomimic_mask(robomimic_file, out, "demoscrub", ["demo_0", "demo_99"])
    with pytest.raises(DemoscrubError, match="no demos kept"):
        write_robomimic_mask(robomimic_file, out, "demoscrub", [])
    with pytest.raises(DemoscrubError, match="'/'"):
        write_robomimic_mask(robomimic_file, out, "a/b", ["demo_0"])
    assert not out.exists()
