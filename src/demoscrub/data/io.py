"""Read and write demonstration sets as CSV, Parquet or NPZ tables.

Column convention: state columns start with ``state.``, action columns with ``action.``; optional
``id`` and ``episode`` columns; any other column is carried through unchanged. Glob patterns
(``--state-cols 'kp_*'``) override the convention.
"""

from __future__ import annotations

import csv
import fnmatch
import os
from collections.abc import Hashable
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from demoscrub.atomic import atomic_path
from demoscrub.data.demoset import DemoSet, locate, show
from demoscrub.errors import DemoscrubError

TABLE_SUFFIXES = (".csv", ".parquet", ".pq", ".npz")


def _split_patterns(patterns: str | list[str] | None, default: str) -> list[str]:
    if patterns is None:
        return [default]
    if isinstance(patterns, str):
        patterns = patterns.split(",")
    return [p.strip() for p in patterns if p.strip()]


def select_columns(columns: list[str], patterns: list[str]) -> list[str]:
    """Columns matching any glob pattern, in file order."""
    return [c for c in columns if any(fnmatch.fnmatchcase(c, p) for p in patterns)]


def unreadable(path: Path, what: str, exc: BaseException) -> DemoscrubError:
    """The error for a file its parser gave up on: one line naming the file and the problem."""
    detail = " ".join(str(exc).split()) or type(exc).__name__
    return DemoscrubError(f"{path}: cannot be read as {what}: {detail}")


def _read_table(path: Path) -> pd.DataFrame:
    suffix = path.suffix.lower()
    if suffix not in TABLE_SUFFIXES:
        raise DemoscrubError(
            f"{path}: unknown format {suffix!r}; expected one of {', '.join(TABLE_SUFFIXES)}"
        )
    what = "npz" if suffix == ".npz" else "csv" if suffix == ".csv" else "parquet"
    # A damaged file makes the parsers fail deep inside with almost any exception type
    # (zipfile.BadZipFile, zlib.error, EOFError, pyarrow's errors, KeyError from corrupt pandas
    # metadata, MemoryError for an absurd stored shape); here every one means the file is bad.
    try:
        if suffix == ".csv":
            return pd.read_csv(path)
        if what == "parquet":
            table = pq.read_table(path)
            # Text cells are decoded only when first used, far from here; bad UTF-8 shows now.
            table.validate(full=True)
            frame = table.to_pandas()
        else:
            with np.load(path, allow_pickle=False) as archive:
                arrays = {k: archive[k] for k in archive.files}
    except Exception as exc:
        raise unreadable(path, what, exc) from exc
    if what == "parquet":
        _check_labels(frame, path)
        return frame
    # numpy reads a member whose name lost its .npy (a damaged directory) as raw bytes.
    raw = [k for k, v in arrays.items() if not isinstance(v, np.ndarray)]
    if raw:
        raise DemoscrubError(f"{path}: member {raw[0]!r} is not a numpy array")
    return _npz_to_frame(arrays, path)


def _check_labels(frame: pd.DataFrame, path: Path) -> None:
    """Refuse ids or episodes that are lists or records (Parquet cells can nest): a label is one
    value that can be compared."""
    for position, name in enumerate(frame.columns):
        column = frame.iloc[:, position]
        if name not in ("id", "episode") or column.dtype != object:
            continue
        nested = [not isinstance(v, Hashable) for v in column]
        if any(nested):
            row = nested.index(True)
            raise DemoscrubError(
                f"{path}: row {row}, column {name!r}: holds a list or record, expected one "
                "label per row"
            )


def _npz_to_frame(arrays: dict[str, np.ndarray], path: Path) -> pd.DataFrame:
    """NPZ layout: ``states`` [N, d] and ``actions`` [N, k] (optionally ``state_names``,
    ``action_names``, ``id``, ``episode``), or one 1-D array per column."""
    if "states" not in arrays and "actions" not in arrays:
        flat = {k: v for k, v in arrays.items() if v.ndim == 1}
        _check_lengths(flat, path)
        return pd.DataFrame(flat)
    for kind in ("state", "action"):
        if f"{kind}s" not in arrays:
            other = "actions" if kind == "state" else "states"
            raise DemoscrubError(f"{path}: has {other!r} but no {kind + 's'!r} array")
    columns: dict[str, np.ndarray] = {}
    for key in ("id", "episode"):
        if key in arrays:
            if arrays[key].ndim != 1:
                raise DemoscrubError(
                    f"{path}: {key!r} has shape {arrays[key].shape}; expected one entry per row"
                )
            columns[key] = arrays[key]
    for kind in ("state", "action"):
        values = arrays[f"{kind}s"]
        if values.ndim not in (1, 2):
            raise DemoscrubError(
                f"{path}: {kind + 's'!r} has shape {values.shape}; expected [rows, columns]"
            )
        # Strings go on to the column check, which names the first cell that is not a number.
        if values.dtype.kind not in "biufUS":
            raise DemoscrubError(
                f"{path}: {kind + 's'!r} holds {values.dtype} values; expected numbers"
            )
        values = values[:, None] if values.ndim == 1 else values
        names = arrays.get(f"{kind}_names")
        if names is None:
            names = [f"{kind}.{i}" for i in range(values.shape[1])]
        elif names.ndim != 1:
            raise DemoscrubError(
                f"{path}: {kind}_names has shape {names.shape}; expected a list of names"
            )
        else:
            names = [str(n) for n in names]
        if len(names) != values.shape[1]:
            raise DemoscrubError(
                f"{path}: {kind}_names has {len(names)} names for {values.shape[1]} columns"
            )
        for j, name in enumerate(names):
            if name in columns:
                raise DemoscrubError(f"{path}: column name {name!r} is given twice")
            columns[name] = values[:, j]
    _check_lengths(columns, path)
    return pd.DataFrame(columns)


def _check_lengths(columns: dict[str, np.ndarray], path: Path) -> None:
    lengths = {len(v) for v in columns.values()}
    if len(lengths) > 1:
        raise DemoscrubError(f"{path}: arrays have different lengths {sorted(lengths)}")


def _expected(patterns, default: str, option: str) -> str:
    if patterns is None:
        return f"{default!r} or {option}"
    shown = _split_patterns(patterns, default)
    return ", ".join(repr(p) for p in shown[:4]) + (" ..." if len(shown) > 4 else "")


def frame_to_demoset(
    frame: pd.DataFrame,
    source: str,
    state_cols: str | list[str] | None = None,
    action_cols: str | list[str] | None = None,
    lines: np.ndarray | None = None,
) -> DemoSet:
    """Validate a table and split it into states, actions, ids, episodes and extra columns.

    ``lines`` gives the file line of every row (text files), for messages.
    """
    columns = [str(c) for c in frame.columns]
    duplicated = sorted({c for c in columns if columns.count(c) > 1})
    if duplicated:
        raise DemoscrubError(f"{source}: column {duplicated[0]!r} appears more than once")
    frame.columns = columns
    state_names = select_columns(columns, _split_patterns(state_cols, "state.*"))
    action_names = select_columns(columns, _split_patterns(action_cols, "action.*"))
    overlap = set(state_names) & set(action_names)
    if overlap:
        raise DemoscrubError(
            f"{source}: column {sorted(overlap)[0]!r} is both a state and an action"
        )
    if not state_names:
        raise DemoscrubError(
            f"{source}: no state columns (expected columns named "
            f"{_expected(state_cols, 'state.*', '--state-cols')}); columns are {columns[:8]}"
        )
    if not action_names:
        raise DemoscrubError(
            f"{source}: no action columns (expected columns named "
            f"{_expected(action_cols, 'action.*', '--action-cols')}); columns are {columns[:8]}"
        )
    if len(frame) < 2:
        raise DemoscrubError(f"{source}: {len(frame)} demonstration(s); at least 2 are needed")
    def where(row: int) -> str:
        return locate(row, lines)

    states = _numeric(frame, state_names, source, where)
    actions = _numeric(frame, action_names, source, where)
    ids = frame["id"].to_numpy() if "id" in frame.columns else None
    if ids is not None and pd.isna(ids).any():
        row = int(np.flatnonzero(pd.isna(ids))[0])
        raise DemoscrubError(f"{source}: {where(row)}, column 'id': missing id")
    episodes = frame["episode"].to_numpy() if "episode" in frame.columns else None
    used = set(state_names) | set(action_names) | {"id", "episode"}
    extra = frame[[c for c in columns if c not in used]].reset_index(drop=True)
    return DemoSet(
        states, actions, state_names, action_names, ids, episodes, extra, source, lines
    )


def _numeric(frame: pd.DataFrame, names: list[str], source: str, where) -> np.ndarray:
    out = np.empty((len(frame), len(names)), dtype=np.float64)
    for j, name in enumerate(names):
        column = frame[name]
        converted = pd.to_numeric(column, errors="coerce")
        bad = converted.isna() & column.notna()
        if bad.any():
            row = int(np.flatnonzero(bad.to_numpy())[0])
            raise DemoscrubError(
                f"{source}: {where(row)}, column {name!r}: {show(column.iloc[row])} is not a "
                "number"
            )
        out[:, j] = converted.to_numpy(dtype=np.float64, na_value=np.nan)
    bad = ~np.isfinite(out)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise DemoscrubError(
            f"{source}: {where(row)}, column {names[col]!r}: {show(frame[names[col]].iloc[row])} "
            "is missing, NaN or infinite"
        )
    return out


def csv_lines(path: Path, n_rows: int) -> np.ndarray:
    """The file line (1-based, as an editor counts) on which each data row of a CSV starts.

    pandas skips blank lines and lets quoted cells span lines; the common file has neither, and
    its rows start on lines 2..n+1 without reading it twice.
    """
    with open(path, "rb") as handle:
        data = handle.read()
    newlines = data.count(b"\n") + (0 if data.endswith(b"\n") or not data else 1)
    if newlines == n_rows + 1 and b'"' not in data:
        return np.arange(2, n_rows + 2)
    starts = []
    with open(path, newline="", encoding="utf-8", errors="replace") as handle:
        # pandas read the file already: its cells may be longer than csv's default field limit.
        reader = csv.reader(handle)
        limit = csv.field_size_limit(len(data) + 1)
        previous = 0
        try:
            for record in reader:
                if record and any(cell.strip() for cell in record):
                    starts.append(previous + 1)
                previous = reader.line_num
        except csv.Error:
            starts = []
        finally:
            csv.field_size_limit(limit)
    if len(starts) != n_rows + 1:
        return np.arange(2, n_rows + 2)
    return np.asarray(starts[1:])


def _check_csv_header(path: Path) -> None:
    """Refuse a repeated column name, which pandas would silently rename (``x``, ``x.1``)."""
    with open(path, newline="", encoding="utf-8", errors="replace") as handle:
        header = next(csv.reader(handle), [])
    seen = set()
    for name in (cell.strip() for cell in header):
        if name in seen and name:
            raise DemoscrubError(f"{path}: line 1: column {name!r} appears more than once")
        seen.add(name)


def read_demoset(
    path: str | os.PathLike,
    state_cols: str | list[str] | None = None,
    action_cols: str | list[str] | None = None,
) -> DemoSet:
    """Read a CSV, Parquet or NPZ demonstration table."""
    path = Path(path)
    if not path.exists():
        raise DemoscrubError(f"{path}: no such file")
    if path.is_dir():
        raise DemoscrubError(f"{path}: is a folder, expected a CSV, Parquet or NPZ file")
    frame = _read_table(path)
    lines = None
    if path.suffix.lower() == ".csv":
        _check_csv_header(path)
        lines = csv_lines(path, len(frame))
    return frame_to_demoset(frame, str(path), state_cols, action_cols, lines)


def _plain_array(values: np.ndarray) -> np.ndarray:
    """Object arrays (strings read from CSV) as unicode, which NPZ stores without pickling."""
    values = np.asarray(values)
    return values.astype(str) if values.dtype == object else values


def write_demoset(demoset: DemoSet, path: str | os.PathLike) -> None:
    """Write ``demoset`` atomically in the format its suffix names."""
    path = Path(path)
    suffix = path.suffix.lower()
    frame = demoset.to_frame()
    with atomic_path(path) as tmp:
        if suffix == ".csv":
            frame.to_csv(tmp, index=False)
        elif suffix in (".parquet", ".pq"):
            frame.to_parquet(tmp, index=False)
        elif suffix == ".npz":
            arrays = {
                "states": demoset.states,
                "actions": demoset.actions,
                "state_names": np.array(demoset.state_names),
                "action_names": np.array(demoset.action_names),
            }
            for key, values in (("id", demoset.ids), ("episode", demoset.episodes)):
                if values is not None:
                    arrays[key] = _plain_array(values)
            with open(tmp, "wb") as handle:
                np.savez(handle, **arrays)
        else:
            raise DemoscrubError(
                f"{path}: unknown output format {suffix!r}; expected .csv, .parquet or .npz"
            )
