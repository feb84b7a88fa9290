"""Demonstration sets: round trips through CSV, Parquet and NPZ, and the refusals of bad input."""

from __future__ import annotations

import hashlib

import numpy as np
import pandas as pd
import pytest

from demoscrub.data.demoset import DemoSet
from demoscrub.data.io import read_demoset, write_demoset
from demoscrub.errors import DemoscrubError


def table(n=5):
    return pd.DataFrame(
        {
            "id": [f"d{i}" for i in range(n)],
            "episode": np.arange(n) // 2,
            "state.x": np.linspace(0, 1, n),
            "state.y": np.arange(n, dtype=float),
            "action.a": np.arange(n) * 0.5,
            "operator": ["ann"] * n,
        }
    )


@pytest.mark.parametrize("suffix", [".csv", ".parquet", ".npz"])
def test_round_trip_keeps_values_names_ids_episodes(tmp_path, suffix):
    src = tmp_path / "in.csv"
    table().to_csv(src, index=False)
    data = read_demoset(src)
    out = tmp_path / f"out{suffix}"
    write_demoset(data, out)
    back = read_demoset(out)
    np.testing.assert_array_equal(back.states, data.states)
    np.testing.assert_array_equal(back.actions, data.actions)
    assert back.state_names == ["state.x", "state.y"]
    assert back.action_names == ["action.a"]
    assert back.ids.astype(str).tolist() == data.ids.astype(str).tolist()
    assert back.episodes.tolist() == data.episodes.tolist()
    if suffix != ".npz":
        assert back.extra["operator"].tolist() == ["ann"] * 5


def test_glob_patterns_override_the_convention(tmp_path):
    frame = pd.DataFrame({"kp_1": [1.0, 2.0], "kp_2": [3.0, 4.0], "joint_a": [0.1, 0.2]})
    path = tmp_path / "t.csv"
    frame.to_csv(path, index=False)
    data = read_demoset(path, state_cols="kp_*", action_cols="joint_*")
    assert data.state_names == ["kp_1", "kp_2"]
    np.testing.assert_array_equal(data.actions[:, 0], [0.1, 0.2])


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda f: f.drop(columns=["state.x", "state.y"]), "no state columns"),
        (lambda f: f.drop(columns=["action.a"]), "no action columns"),
        (
            lambda f: f.assign(**{"state.y": ["1", "2", "oops", "4", "5"]}),
            # Data row 2 is file line 4, after the header: the line an editor shows.
            "line 4, column 'state.y': 'oops' is not a number",
        ),
        (
            lambda f: f.assign(**{"action.a": [0, 1, np.nan, 3, 4]}),
            "line 4, column 'action.a': nan is missing",
        ),
        (lambda f: f.assign(**{"state.x": [0, np.inf, 2, 3, 4]}), "line 3, column 'state.x'"),
        (lambda f: f.iloc[:1], "at least 2"),
        (lambda f: f.assign(id=["a", "b", "a", "c", "d"]), "line 4: duplicate id 'a'"),
    ],
)
def test_bad_tables_are_refused_with_the_place_named(tmp_path, edit, message):
    path = tmp_path / "bad.csv"
    edit(table()).to_csv(path, index=False)
    with pytest.raises(DemoscrubError, match=message):
        read_demoset(path)


def test_missing_file_and_unknown_format(tmp_path):
    with pytest.raises(DemoscrubError, match="no such file"):
        read_demoset(tmp_path / "absent.csv")
    (tmp_path / "x.txt").write_text("a")
    with pytest.raises(DemoscrubError, match="unknown format"):
        read_demoset(tmp_path / "x.txt")


def test_dimension_mismatch_between_sets_names_the_extra_column():
    a = DemoSet(np.zeros((3, 2)), np.zeros((3, 1)), source="train.csv")
    b = DemoSet(np.zeros((3, 3)), np.zeros((3, 1)), source="ref.csv")
    with pytest.raises(
        DemoscrubError, match="ref.csv: its state columns are not those of train.csv: "
        "missing none, extra 'state.2'"
    ):
        a.check_compatible(b)


def test_columns_are_matched_by_name_not_position():
    rng = np.random.default_rng(0)
    a = DemoSet(rng.normal(size=(4, 2)), rng.normal(size=(4, 2)), ["s.x", "s.y"], ["a.u", "a.v"])
    b = DemoSet(a.states[:, ::-1], a.actions[:, ::-1], ["s.y", "s.x"], ["a.v", "a.u"])
    aligned = a.check_compatible(b)
    np.testing.assert_array_equal(aligned.states, a.states)
    np.testing.assert_array_equal(aligned.actions, a.actions)
    assert aligned.state_names == a.state_names and aligned.action_names == a.action_names
    renamed = DemoSet(a.states, a.actions, ["s.x", "s.z"], ["a.u", "a.v"], source="ref.csv")
    with pytest.raises(DemoscrubError, match="missing 's.y', extra 's.z'"):
        a.check_compatible(renamed)


def test_line_numbers_count_blank_lines_and_quoted_newlines(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text(
        'state.x,action.a,note\n1,2,"two\nlines"\n\n3,4,x\n5,oops,y\n'
    )
    with pytest.raises(DemoscrubError, match="line 6, column 'action.a': 'oops'"):
        read_demoset(path)


def test_a_repeated_header_is_refused_not_renamed(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("state.x,state.x,action.a\n1,2,3\n4,5,6\n")
    with pytest.raises(DemoscrubError, match="line 1: column 'state.x' appears more than once"):
        read_demoset(path)


def test_writing_is_atomic_and_never_touches_the_input(tmp_path):
    src = tmp_path / "in.csv"
    table().to_csv(src, index=False)
    before = hashlib.sha256(src.read_bytes()).hexdigest()
    data = read_demoset(src)
    out = tmp_path / "out.csv"
    out.write_text("old")
    with pytest.raises(DemoscrubError):
        write_demoset(data, tmp_path / "out.xlsx")
    write_demoset(data.subset([0, 2]), out)
    assert len(read_demoset(out)) == 2
    assert hashlib.sha256(src.read_bytes()).hexdigest() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.csv", "out.csv"]


def npz_of(path, **arrays):
    # savez pickles object arrays; the reader must refuse them rather than unpickle them.
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("keep", [0, 30, 200, -40, -1])
def test_a_truncated_npz_is_refused_naming_the_file(tmp_path, keep):
    src = tmp_path / "in.csv"
    table().to_csv(src, index=False)
    whole = tmp_path / "whole.npz"
    write_demoset(read_demoset(src), whole)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(whole.read_bytes()[:keep])
    with pytest.raises(DemoscrubError, match=r"cut\.npz: cannot be read as npz: ") as info:
        read_demoset(cut)
    assert "\n" not in str(info.value)


def test_a_damaged_parquet_is_refused_in_one_line(tmp_path):
    path = tmp_path / "t.parquet"
    table().to_parquet(path, index=False)
    data = bytearray(path.read_bytes())
    data[len(data) // 3 : len(data) // 3 + 64] = bytes(64)
    path.write_bytes(bytes(data))
    with pytest.raises(DemoscrubError, match=r"t\.parquet: cannot be read as parquet: ") as info:
        read_demoset(path)
    assert "\n" not in str(info.value)


STATES = np.zeros((4, 2))
ACTIONS = np.zeros((4, 1))


@pytest.mark.parametrize(
    ("arrays", "message"),
    [
        (
            {"states": np.array([1.0, "a"], dtype=object), "actions": ACTIONS},
            "cannot be read as npz: Object arrays cannot be loaded",
        ),
        ({"states": np.zeros((4, 2, 2)), "actions": ACTIONS}, r"'states' has shape \(4, 2, 2\)"),
        ({"states": np.float64(1.0), "actions": ACTIONS}, r"'states' has shape \(\)"),
        ({"states": STATES, "actions": np.ones((4, 1), complex)}, "holds complex128 values"),
        ({"states": STATES, "actions": ACTIONS[:3]}, r"different lengths \[3, 4\]"),
        ({"states": STATES, "actions": ACTIONS, "id": np.zeros((4, 2))}, "'id' has shape"),
        (
            {"states": STATES, "actions": ACTIONS, "state_names": np.array([["a", "b"]])},
            "state_names has shape",
        ),
        (
            {"states": STATES, "actions": ACTIONS, "state_names": np.array(["a", "b", "c"])},
            "state_names has 3 names for 2 columns",
        ),
        (
            {
                "states": STATES,
                "actions": ACTIONS,
                "state_names": np.array(["state.x", "state.y"]),
                "action_names": np.array(["state.x"]),
            },
            "'state.x' is given twice",
        ),
        ({"states": STATES}, "has 'states' but no 'actions'"),
        ({"state.x": np.zeros(4), "action.a": np.zeros(3)}, r"different lengths \[3, 4\]"),
    ],
)
def test_ill_shaped_npz_arrays_are_refused_naming_the_file(tmp_path, arrays, message):
    with pytest.raises(DemoscrubError, match=message) as info:
        read_demoset(npz_of(tmp_path / "bad.npz", **arrays))
    assert str(tmp_path / "bad.npz") in str(info.value)


def test_parquet_text_that_is_not_utf8_is_refused_at_reading(tmp_path):
    path = tmp_path / "t.parquet"
    table().assign(id=[f"q{i}" for i in range(5)]).to_parquet(path, index=False, compression=None)
    path.write_bytes(path.read_bytes().replace(b"q3", b"q\xff"))
    with pytest.raises(DemoscrubError, match=r"t\.parquet: cannot be read as parquet: .*UTF8"):
        read_demoset(path)


def test_parquet_ids_that_are_lists_are_refused_naming_the_row(tmp_path):
    path = tmp_path / "t.parquet"
    table().assign(id=[[i] for i in range(5)]).to_parquet(path, index=False)
    with pytest.raises(DemoscrubError, match="row 0, column 'id': holds a list or record"):
        read_demoset(path)


def test_an_npz_member_that_is_not_a_numpy_array_is_named(tmp_path):
    import zipfile

    path = tmp_path / "raw.npz"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("states", b"abc")  # no .npy: numpy hands back the raw bytes
        archive.writestr("actions.npy", b"")
    with pytest.raises(DemoscrubError, match="member 'states' is not a numpy array"):
        read_demoset(path)
