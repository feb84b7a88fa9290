"""Damaged inputs never crash the command line.

Hypothesis damages valid CSV, Parquet, NPZ and robomimic HDF5 files (truncation, overwritten
bytes, cells replaced by text, blanks, huge numbers or NaN, arrays and datasets of the wrong
type, shape or length) and runs the real command on them. Every run either succeeds (exit 0) or
is refused with exactly one line ``demoscrub: error: ...`` naming the damaged file (exit 2),
never a traceback; the inputs are unchanged; a refused run leaves nothing behind in the folder.
"""

from __future__ import annotations

import functools
import io
import json
import tempfile
import traceback
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import array_shapes, arrays
from test_lerobot import WRITERS
from test_minari import write_minari

from demoscrub.cli.main import cli

# Deterministic and bounded: the whole file runs in well under a minute and a half.
FUZZ = settings(
    max_examples=100,
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
N_ROWS = 12
FAST = ["--policy", "linear", "--detector", "residual", "-q"]


def valid_frame() -> pd.DataFrame:
    rng = np.random.default_rng(0)
    return pd.DataFrame(
        {
            "id": [f"d{i}" for i in range(N_ROWS)],
            "episode": np.arange(N_ROWS) // 3,
            "state.x": rng.normal(size=N_ROWS),
            "state.y": rng.normal(size=N_ROWS),
            "action.a": rng.normal(size=N_ROWS),
            "operator": ["ann", "bob"] * (N_ROWS // 2),
        }
    )


def npz_arrays() -> dict[str, np.ndarray]:
    frame = valid_frame()
    return {
        "states": frame[["state.x", "state.y"]].to_numpy(),
        "actions": frame[["action.a"]].to_numpy(),
        "state_names": np.array(["state.x", "state.y"]),
        "action_names": np.array(["action.a"]),
        "id": frame["id"].to_numpy(dtype=str),
        "episode": frame["episode"].to_numpy(),
    }


def npz_bytes(arrays: dict[str, np.ndarray], compressed: bool = False) -> bytes:
    buffer = io.BytesIO()
    # Object arrays are pickled here on purpose: the reader must refuse them, not unpickle them.
    (np.savez_compressed if compressed else np.savez)(buffer, **arrays)
    return buffer.getvalue()


def parquet_bytes(table: pa.Table) -> bytes:
    buffer = io.BytesIO()
    pq.write_table(table, buffer)
    return buffer.getvalue()


MASKS = {"mask/a": ["demo_0", "demo_1", "demo_2"], "mask/b": ["demo_3", "demo_4", "demo_5"]}


def robomimic_layout(f: h5py.File) -> None:
    """Six demos of five steps: low-dimensional pos and grip, an image key, two filter keys."""
    rng = np.random.default_rng(1)
    for d in range(6):
        demo = f.create_group(f"data/demo_{d}")
        demo.create_dataset("obs/pos", data=rng.normal(size=(5, 3)).astype(np.float32))
        demo.create_dataset("obs/grip", data=rng.uniform(size=(5, 1)))
        demo.create_dataset("obs/image", data=np.zeros((5, 4, 4, 3), np.uint8))
        demo.create_dataset("actions", data=rng.normal(size=(5, 2)))
    for mask, demos in MASKS.items():
        f[mask] = np.array(demos, dtype="S")


def hdf5_bytes(edit: Callable[[h5py.File], None] = lambda f: None) -> bytes:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "f.hdf5"
        with h5py.File(path, "w") as f:
            robomimic_layout(f)
            edit(f)
        return path.read_bytes()


@functools.cache
def valid_files() -> dict[str, bytes]:
    frame = valid_frame()
    return {
        "csv": frame.to_csv(index=False).encode(),
        "parquet": parquet_bytes(pa.Table.from_pandas(frame, preserve_index=False)),
        "npz": npz_bytes(npz_arrays()),
        # Damage to deflated members fails differently (zlib.error, EOFError).
        "compressed npz": npz_bytes(npz_arrays(), compressed=True),
        "hdf5": hdf5_bytes(),
    }


def table_command(command: str, damaged: str, data: bytes, suffix: str):
    """TRAIN and REF of one table format, the ``damaged`` one replaced by ``data``."""
    inputs = {f"train.{suffix}": valid_files()[suffix], f"ref.{suffix}": valid_files()[suffix]}
    inputs[f"{damaged}.{suffix}"] = data
    return inputs, [command, f"train.{suffix}", f"ref.{suffix}", "--out", "o.csv", *FAST]


def robomimic_command(command: str, data: bytes):
    """Training and reference demos from the filter keys of one robomimic file."""
    out = "o.csv" if command == "influence" else "o.hdf5"
    masks = ["--train-mask", "a", "--ref-mask", "b", "--obs-keys", "pos,grip"]
    return {"demos.hdf5": data}, [command, "demos.hdf5", *masks, "--out", out, *FAST]


def check_run(inputs: dict[str, bytes], args: list[str], damaged: str) -> None:
    """Run the command in a fresh folder and check every property of the module docstring."""
    with tempfile.TemporaryDirectory() as name:
        folder = Path(name)
        for file, data in inputs.items():
            (folder / file).parent.mkdir(parents=True, exist_ok=True)
            (folder / file).write_bytes(data)
        given = {str(p) for file in inputs for p in [Path(file), *Path(file).parents[:-1]]}
        args = [str(folder / a) if a in given or a.startswith("o.") else a for a in args]
        result = CliRunner().invoke(cli, args)
        if result.exception is not None and not isinstance(result.exception, SystemExit):
            raise AssertionError(
                "traceback:\n" + "".join(traceback.format_exception(*result.exc_info))
            )
        assert result.exit_code in (0, 2), result.output
        for file, data in inputs.items():
            assert (folder / file).read_bytes() == data, f"{file} was modified"
        left = {str(p.relative_to(folder)) for p in folder.rglob("*")}
        out = Path(args[args.index("--out") + 1]).name
        if result.exit_code == 0:
            assert left == given | {out}
            return
        lines = result.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("demoscrub: error: "), result.output
        assert damaged in lines[0], lines[0]
        assert left == given, f"a failed run left {sorted(left - given)}"


@st.composite
def damaged_bytes(draw, data: bytes) -> bytes:
    """``data`` truncated, with bytes overwritten, or with a block zeroed."""
    kind = draw(st.sampled_from(["truncate", "overwrite", "zero"]))
    if kind == "truncate":
        return data[: draw(st.integers(0, len(data) - 1))]
    out = bytearray(data)
    if kind == "overwrite":
        changes = st.tuples(st.integers(0, len(data) - 1), st.integers(0, 255))
        for position, value in draw(st.lists(changes, min_size=1, max_size=8)):
            out[position] = value
    else:
        start = draw(st.integers(0, len(data) - 1))
        length = min(draw(st.integers(1, 256)), len(data) - start)
        out[start : start + length] = bytes(length)
    return bytes(out)


COMMANDS = st.sampled_from(["influence", "clean"])
WHICH = st.sampled_from(["train", "ref"])


@FUZZ
@given(
    command=COMMANDS,
    damaged=WHICH,
    kind=st.sampled_from(["csv", "parquet", "npz", "compressed npz"]),
    data=st.data(),
)
def test_damaged_table_bytes_are_refused_in_one_line(command, damaged, kind, data):
    content = data.draw(damaged_bytes(valid_files()[kind]))
    suffix = kind.split()[-1]
    inputs, args = table_command(command, damaged, content, suffix)
    check_run(inputs, args, f"{damaged}.{suffix}")


@FUZZ
@given(command=COMMANDS, data=st.data())
def test_damaged_hdf5_bytes_are_refused_in_one_line(command, data):
    content = data.draw(damaged_bytes(valid_files()["hdf5"]))
    inputs, args = robomimic_command(command, content)
    check_run(inputs, args, "demos.hdf5")


CELLS = st.one_of(
    st.sampled_from(
        [
            "",
            " ",
            "abc",
            "nan",
            "NaN",
            "-inf",
            "inf",
            "1e400",
            "-1e400",
            "1e-400",
            "9" * 400,
            "0x1F",
            "1,5",
            '"',
            '"open',
            "\n",
            "\r",
            "\x00",
            "\ufeff",
            "True",
            "None",
            "[1, 2]",
            "1_000",
            "١٢",
            "state.x",
            "action.a",
            "id",
            "episode",
        ]
    ),
    st.text(max_size=12),
    st.floats().map(repr),
    st.integers().map(str),
)


@st.composite
def mutated_csv(draw) -> bytes:
    """The valid CSV with cells (the header's too) replaced and rows cut short or lengthened."""
    rows = [line.split(",") for line in valid_files()["csv"].decode().splitlines()]
    for _ in range(draw(st.integers(1, 6))):
        row = draw(st.integers(0, len(rows) - 1))
        column = draw(st.integers(0, len(rows[row])))
        action = draw(st.sampled_from(["replace", "replace", "replace", "insert", "delete"]))
        if action == "insert":
            rows[row].insert(column, draw(CELLS))
        elif action == "delete" and column < len(rows[row]):
            del rows[row][column]
        elif column < len(rows[row]):
            rows[row][column] = draw(CELLS)
    return "".join(",".join(row) + "\n" for row in rows).encode("utf-8", "surrogatepass")


@FUZZ
@given(command=COMMANDS, damaged=WHICH, content=mutated_csv())
def test_csv_cell_mutations_are_refused_in_one_line(command, damaged, content):
    inputs, args = table_command(command, damaged, content, "csv")
    check_run(inputs, args, f"{damaged}.csv")


def column_values(n: int) -> st.SearchStrategy[pa.Array]:
    """A column of ``n`` values of some type a demonstration table should not hold (or should)."""
    of = functools.partial(st.lists, min_size=n, max_size=n)
    return st.one_of(
        of(st.text(max_size=5)).map(pa.array),
        of(st.none() | st.floats()).map(lambda v: pa.array(v, pa.float64())),
        of(st.sampled_from([0.0, 1e308, -1e308, np.inf, np.nan, 5e-324])).map(pa.array),
        of(st.integers(-(2**63), 2**63 - 1) | st.none()).map(lambda v: pa.array(v, pa.int64())),
        of(st.booleans() | st.none()).map(lambda v: pa.array(v, pa.bool_())),
        of(st.lists(st.floats(), max_size=3)).map(pa.array),
        of(st.binary(max_size=4)).map(pa.array),
        of(st.dates()).map(pa.array),
        of(st.decimals(places=2, min_value=-1000, max_value=1000)).map(pa.array),
        of(st.fixed_dictionaries({"u": st.floats()})).map(pa.array),
        of(st.sampled_from(["a", "b"])).map(lambda v: pa.array(v).dictionary_encode()),
    )


NAMES = st.sampled_from(["state.x", "state.y", "action.a", "id", "episode", "", "state.z"])


@st.composite
def mutated_parquet(draw) -> bytes:
    """The valid table with columns replaced by other types, renamed, dropped or shortened."""
    table = pa.Table.from_pandas(valid_frame(), preserve_index=False)
    for _ in range(draw(st.integers(1, 3))):
        position = draw(st.integers(0, table.num_columns - 1))
        action = draw(st.sampled_from(["values", "values", "rename", "drop", "rows"]))
        if action == "values":
            values = draw(column_values(table.num_rows))
            table = table.set_column(position, table.column_names[position], values)
        elif action == "rename":
            names = table.column_names
            names[position] = draw(NAMES)
            table = table.rename_columns(names)
        elif action == "drop" and table.num_columns > 1:
            table = table.remove_column(position)
        else:
            table = table.slice(0, draw(st.integers(0, table.num_rows)))
    return parquet_bytes(table)


@FUZZ
@given(command=COMMANDS, damaged=WHICH, content=mutated_parquet())
def test_parquet_column_mutations_are_refused_in_one_line(command, damaged, content):
    inputs, args = table_command(command, damaged, content, "parquet")
    check_run(inputs, args, f"{damaged}.parquet")


def odd_arrays(dtypes: list) -> st.SearchStrategy[np.ndarray]:
    return arrays(
        dtype=st.sampled_from(dtypes),
        shape=array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=N_ROWS + 1),
    )


NPZ_DTYPES = [
    np.float64,
    np.float16,
    np.int64,
    np.bool_,
    np.complex128,
    "U5",
    "S5",
    "M8[D]",
    "m8[s]",
    np.dtype([("a", "<f8")]),
]
NPZ_VALUE = st.one_of(
    st.none(),
    odd_arrays(NPZ_DTYPES),
    st.integers(0, 3).map(lambda n: np.array([1, "a", None] * n, dtype=object)),
)


@st.composite
def mutated_npz(draw) -> bytes:
    """The valid arrays, some replaced by arrays of any type and shape, dropped (None) or added."""
    arrays_ = npz_arrays()
    if draw(st.booleans()):
        # The other layout: one 1-D array per column.
        arrays_ = {c: v.to_numpy() for c, v in valid_frame().items() if c != "operator"}
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from([*arrays_, "extra"]))
        value = draw(NPZ_VALUE)
        if value is None:
            arrays_.pop(key, None)
        else:
            arrays_[key] = value
    return npz_bytes(arrays_)


@FUZZ
@given(command=COMMANDS, damaged=WHICH, content=mutated_npz())
def test_npz_array_mutations_are_refused_in_one_line(command, damaged, content):
    inputs, args = table_command(command, damaged, content, "npz")
    check_run(inputs, args, f"{damaged}.npz")


HDF5_TARGETS = [
    "data",
    "data/demo_1",
    "data/demo_4",
    "data/demo_1/obs",
    "data/demo_1/obs/pos",
    "data/demo_4/obs/grip",
    "data/demo_1/obs/image",
    "data/demo_1/actions",
    "data/demo_4/actions",
    "data/demo_7",
    "mask",
    "mask/a",
    "mask/b",
]
HDF5_DTYPES = [
    np.float64,
    np.float32,
    np.float16,
    np.int64,
    np.uint8,
    np.bool_,
    np.complex128,
    "S7",
]
# A filter key's own demos (so that the two keys stay disjoint), stored oddly.
MASK_EDITS = {
    "names as text": lambda demos: np.array(demos, dtype=object),
    "an absent demo": lambda demos: np.array([*demos, "demo_9"], dtype="S"),
    "not UTF-8": lambda demos: np.array([*demos, b"\xff\xfe"], dtype="S"),
    "no names": lambda demos: np.array([], dtype="S1"),
    "names 2-D": lambda demos: np.array(demos, dtype="S")[:, None],
}
HDF5_VALUE = st.one_of(
    st.sampled_from(["delete", "group", "soft link", "external link"]),
    odd_arrays(HDF5_DTYPES),
    st.sampled_from(sorted(MASK_EDITS)),
)


def hdf5_edit(edits: list[tuple[str, object]]) -> Callable[[h5py.File], None]:
    def apply(f: h5py.File) -> None:
        for target, value in edits:
            # An edit that an earlier one ruled out (a dataset where its parent group was) is
            # skipped; what the file then holds is still a damaged robomimic file.
            try:
                if target in f:
                    del f[target]
                if isinstance(value, str) and value in MASK_EDITS:
                    value = MASK_EDITS[value](MASKS.get(target, ["demo_0"]))
                if isinstance(value, np.ndarray):
                    dtype = h5py.string_dtype() if value.dtype == object else None
                    f.create_dataset(target, data=value, dtype=dtype)
                elif value == "group":
                    f.create_group(target)
                elif value == "soft link":
                    f[target] = h5py.SoftLink("/nowhere")
                elif value == "external link":
                    f[target] = h5py.ExternalLink("absent.hdf5", "/data")
            except (TypeError, ValueError, KeyError, OSError, RuntimeError):
                continue

    return apply


@FUZZ
@given(
    command=COMMANDS,
    edits=st.lists(st.tuples(st.sampled_from(HDF5_TARGETS), HDF5_VALUE), min_size=1, max_size=3),
)
def test_robomimic_structure_mutations_are_refused_in_one_line(command, edits):
    inputs, args = robomimic_command(command, hdf5_bytes(hdf5_edit(edits)))
    check_run(inputs, args, "demos.hdf5")


def folder_files(write: Callable[[Path], object], name: str) -> dict[str, bytes]:
    """The files of a data set folder that ``write`` makes, by path from its parent."""
    with tempfile.TemporaryDirectory() as parent:
        write(Path(parent) / name)
        return {
            str(p.relative_to(parent)): p.read_bytes()
            for p in sorted(Path(parent).rglob("*"))
            if p.is_file()
        }


@st.composite
def mutated_json(draw, text: str, jsonl: bool) -> bytes:
    """One value anywhere in a JSON document (or a line of a JSON lines file) replaced by any
    JSON value."""
    lines = text.splitlines() if jsonl else [text]
    line = draw(st.integers(0, len(lines) - 1))
    document = json.loads(lines[line])
    places: list[tuple[object, object]] = []

    def visit(node):
        keys = (
            node if isinstance(node, dict) else range(len(node)) if isinstance(node, list) else []
        )
        for key in keys:
            places.append((node, key))
            visit(node[key])

    visit(document)
    if places:
        node, key = draw(st.sampled_from(places))
        node[key] = draw(JSON)
    else:
        document = draw(JSON)
    lines[line] = json.dumps(document)
    return "\n".join(lines).encode()


JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3)
    ),
    max_leaves=5,
)
EPISODES = ["--train-episodes", "0,1", "--ref-episodes", "2,3"]


@FUZZ
@given(version=st.sampled_from(["v2.1", "v3.0"]), data=st.data())
def test_damaged_lerobot_folders_are_refused_in_one_line(version, data):
    inputs = dict(folder_files(WRITERS[version], "lerobot_ds"))
    file = data.draw(st.sampled_from(sorted(inputs)))
    if file.endswith((".json", ".jsonl")) and data.draw(st.booleans()):
        inputs[file] = data.draw(mutated_json(inputs[file].decode(), file.endswith(".jsonl")))
    else:
        inputs[file] = data.draw(damaged_bytes(inputs[file]))
    args = ["influence", "lerobot_ds", *EPISODES, "--out", "o.csv", *FAST]
    check_run(inputs, args, "lerobot_ds")


@FUZZ
@given(data=st.data())
def test_damaged_minari_files_are_refused_in_one_line(data):
    inputs = dict(folder_files(write_minari, "minari_ds"))
    file = "minari_ds/data/main_data.hdf5"
    inputs[file] = data.draw(damaged_bytes(inputs[file]))
    args = ["influence", "minari_ds", "--train-episodes", "0,1", "--ref-episodes", "2,10"]
    check_run(inputs, [*args, "--out", "o.csv", *FAST], "main_data.hdf5")
