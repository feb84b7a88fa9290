"""Results as JSON values: what the command line prints with ``--json`` and results.json holds."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np
import pandas as pd


def jsonable(value, digits: int | None = 7):
    """``value`` as JSON values: dataclasses and mappings to objects (keys as strings), arrays and
    DataFrames to lists (a DataFrame as one object per row), numpy scalars to numbers, NaN and
    infinities to null, anything else to its string.

    Floats keep ``digits`` significant digits (all of them with None).
    """
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return jsonable(dataclasses.asdict(value), digits)
    if isinstance(value, Mapping):
        return {str(k): jsonable(v, digits) for k, v in value.items()}
    if isinstance(value, pd.DataFrame):
        return [jsonable(row, digits) for row in value.to_dict(orient="records")]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist(), digits)
    if isinstance(value, list | tuple):
        return [jsonable(v, digits) for v in value]
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        value = float(value)
        if not math.isfinite(value):
            return None
        return value if digits is None else float(f"{value:.{digits}g}")
    if value is None or isinstance(value, str):
        return value
    return str(value)
