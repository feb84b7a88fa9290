"""Minari: episodes read without their final observation, dict observations, kept episodes."""

import hashlib
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from demoscrub.data.minari import list_episodes, read_minari, write_kept_episodes
from demoscrub.errors import DemoscrubError

LENGTHS = {0: 3, 1: 2, 2: 4, 10: 1}


def observations(episode: int, length: int) -> np.ndarray:
    """length + 1 observations, as Minari records them; values encode episode, step, column."""
    return 100 * episode + 10 * np.arange(length + 1)[:, None] + np.arange(4)


def actions(episode: int, length: int) -> np.ndarray:
    return -(100 * episode + 10 * np.arange(length)[:, None] + np.arange(2))


def write_minari(root: Path, dict_obs: bool = False) -> Path:
    """A Minari data set folder: data/main_data.hdf5 with episode_<id> groups."""
    file = root / "data" / "main_data.hdf5"
    file.parent.mkdir(parents=True)
    with h5py.File(file, "w") as f:
        f.attrs["total_episodes"] = len(LENGTHS)
        for episode, length in LENGTHS.items():
            group = f.create_group(f"episode_{episode}")
            group.attrs["id"] = episode
            group.attrs["total_steps"] = length
            obs = observations(episode, length)
            if dict_obs:
                group["observations/agent/pos"] = obs[:, :2]
                group["observations/goal"] = obs[:, 2:]
                group["observations/camera"] = np.zeros((length + 1, 4, 4, 3), np.uint8)
            else:
                group["observations"] = obs.astype(np.float32)
            group["actions"] = actions(episode, length)
            group["rewards"] = np.zeros(length)
            group["terminations"] = np.zeros(length, bool)
            group["truncations"] = np.zeros(length, bool)
    (root / "data" / "metadata.json").write_text("{}")
    return root


def test_reads_episodes_in_id_order_without_the_last_observation(tmp_path):
    root = write_minari(tmp_path / "ds")
    ds = read_minari(root)
    order = [0, 1, 2, 10]
    np.testing.assert_array_equal(
        ds.states, np.vstack([observations(e, LENGTHS[e])[:-1] for e in order])
    )
    np.testing.assert_array_equal(ds.actions, np.vstack([actions(e, LENGTHS[e]) for e in order]))
    assert list(ds.episodes) == [e for e in order for _ in range(LENGTHS[e])]
    assert ds.ids[0] == "0:0" and ds.ids[-1] == "10:0"
    assert ds.state_names == [f"state[{i}]" for i in range(4)]
    assert ds.action_names == ["action[0]", "action[1]"]


def test_the_data_file_itself_and_an_episode_subset(tmp_path):
    root = write_minari(tmp_path / "ds")
    ds = read_minari(root / "data" / "main_data.hdf5", episodes=[2])
    np.testing.assert_array_equal(ds.states, observations(2, 4)[:-1])
    with pytest.raises(DemoscrubError, match=r"no episode\(s\) \[5\]"):
        read_minari(root, episodes=[5])


def test_dict_observations_take_the_chosen_keys(tmp_path):
    root = write_minari(tmp_path / "ds", dict_obs=True)
    ds = read_minari(root, obs_keys="goal,agent/pos")
    obs = observations(1, 2)[:-1]
    rows = ds.episodes == 1
    np.testing.assert_array_equal(ds.states[rows], np.hstack([obs[:, 2:], obs[:, :2]]))
    assert ds.state_names == [
        "state.goal[0]",
        "state.goal[1]",
        "state.agent/pos[0]",
        "state.agent/pos[1]",
    ]


def test_dict_observations_need_known_low_dimensional_keys(tmp_path):
    root = write_minari(tmp_path / "ds", dict_obs=True)
    with pytest.raises(DemoscrubError, match="is a dict; choose keys from: agent/pos"):
        read_minari(root)
    with pytest.raises(DemoscrubError, match="no key 'velocity'"):
        read_minari(root, obs_keys="velocity")
    with pytest.raises(DemoscrubError, match="'state.camera' holds images"):
        read_minari(root, obs_keys="camera")


def test_observation_count_must_exceed_actions_by_one(tmp_path):
    root = write_minari(tmp_path / "ds")
    with h5py.File(root / "data" / "main_data.hdf5", "r+") as f:
        del f["episode_1/observations"]
        f["episode_1/observations"] = np.zeros((2, 4))
    with pytest.raises(DemoscrubError, match="episode_1: expected one more observation"):
        read_minari(root)


def test_not_minari_is_refused(tmp_path):
    with pytest.raises(DemoscrubError, match="no Minari data file"):
        read_minari(tmp_path)


def test_kept_episodes_written_as_json_list_original_unchanged(tmp_path):
    root = write_minari(tmp_path / "ds")
    file = root / "data" / "main_data.hdf5"
    before = hashlib.sha256(file.read_bytes()).hexdigest()
    out = write_kept_episodes(root, [10, 0, 2], tmp_path / "kept.json")
    assert json.loads(out.read_text()) == [0, 2, 10]
    assert hashlib.sha256(file.read_bytes()).hexdigest() == before
    assert list_episodes(root) == [0, 1, 2, 10]
    with pytest.raises(DemoscrubError, match=r"\[7\]"):
        write_kept_episodes(root, [0, 7], tmp_path / "bad.json")
    assert not (tmp_path / "bad.json").exists()


def test_a_truncated_data_file_is_refused_in_one_line_naming_it(tmp_path):
    file = write_minari(tmp_path / "ds") / "data" / "main_data.hdf5"
    file.write_bytes(file.read_bytes()[:2500])
    with pytest.raises(DemoscrubError, match="main_data.hdf5: cannot be read as HDF5: ") as info:
        read_minari(file)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("episode_1", np.zeros(3), "episode_1 is an array, not an episode group"),
        ("episode_01", np.zeros(3), "groups episode_01 and episode_1 are one episode"),
        ("episode_1/actions", np.float64(1.0), "episode_1/actions: a single value"),
        ("episode_1/actions", np.array([b"up", b"up"]), "episode_1/actions: values of type"),
        ("episode_1/observations", np.zeros((3, 5)), "episode_1: has 5 state and 2 action"),
    ],
)
def test_odd_datasets_are_refused_naming_the_place(tmp_path, name, value, message):
    file = write_minari(tmp_path / "ds") / "data" / "main_data.hdf5"
    with h5py.File(file, "r+") as f:
        if name in f:
            del f[name]
        f[name] = value
    with pytest.raises(DemoscrubError, match=message) as info:
        read_minari(file)
    assert str(file) in str(info.value)
