"""A teacher's keep / remove verdicts: a small value type, and the file that holds them.

The file is JSON (or CSV by its suffix) with one entry per judged item: ``id``, ``decision``
(``keep`` or ``remove``), ``time`` (UTC, ISO 8601) and ``score`` (the detector's score when the
teacher decided). Every save replaces the whole file atomically (a temporary file beside it,
flushed to disk, then renamed onto it), so a server killed mid-review leaves either the previous
or the new file, never a truncated one; a review reopened on it continues where it stopped.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from demoscrub.atomic import atomic_path
from demoscrub.errors import DemoscrubError

KEEP, REMOVE = "keep", "remove"
VERDICTS = (KEEP, REMOVE)
#: What an item is: one demonstration (a row) or a whole episode.
UNITS = ("demonstration", "episode")
FORMAT = "demoscrub-review-decisions"
CSV_COLUMNS = ("id", "unit", "decision", "time", "score")


@dataclass(frozen=True)
class Decision:
    """One verdict on one item."""

    id: str
    decision: str
    time: str
    score: float


@dataclass(frozen=True)
class Decisions:
    """The verdicts of one review, in the order they were last given."""

    unit: str = "demonstration"
    entries: tuple[Decision, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if self.unit not in UNITS:
            raise DemoscrubError(f"unknown unit {self.unit!r}; expected one of {', '.join(UNITS)}")

    def verdicts(self) -> dict[str, str]:
        """Item id -> ``keep`` or ``remove``."""
        return {d.id: d.decision for d in self.entries}

    def decide(self, item: str, decision: str, score: float, time: str | None = None) -> Decisions:
        """These verdicts with ``item`` judged ``decision`` (a judged item moves to the end)."""
        if decision not in VERDICTS:
            raise DemoscrubError(f"unknown decision {decision!r}; expected keep or remove")
        entry = Decision(str(item), decision, time or utc_now(), float(score))
        return replace(self, entries=(*(d for d in self.entries if d.id != entry.id), entry))

    def forget(self, item: str) -> Decisions:
        """These verdicts with ``item`` back to pending."""
        return replace(self, entries=tuple(d for d in self.entries if d.id != str(item)))

    def restore(self, entry: Decision | None, item: str) -> Decisions:
        """``item`` back to ``entry`` (its earlier verdict), or to pending when None."""
        undone = self.forget(item)
        return undone if entry is None else replace(undone, entries=(*undone.entries, entry))

    def masks(self, keys: Iterable[str], unit: str, source: str = "decisions") -> tuple:
        """Boolean (keep, remove) masks over the items named ``keys`` (in order).

        Refuses verdicts on another unit than ``unit`` and ids that name no item, so a file from
        another data set or grouping is not silently ignored."""
        keys = np.asarray([str(k) for k in keys])
        if self.unit != unit:
            grouping = "--group-by episode" if self.unit == "episode" else "--group-by none"
            raise DemoscrubError(
                f"{source}: the verdicts judge {self.unit}s but {unit}s are handled; give "
                f"{grouping}"
            )
        verdicts = self.verdicts()
        unknown = sorted(set(verdicts) - set(keys.tolist()))
        if unknown:
            raise DemoscrubError(
                f"{source}: {len(unknown)} verdict(s) name no {unit} of the data set, e.g. "
                f"{unknown[0]!r}"
            )
        judged = np.array([verdicts.get(k, "") for k in keys.tolist()])
        return judged == KEEP, judged == REMOVE


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z")


def _is_csv(path: Path) -> bool:
    return path.suffix.lower() == ".csv"


def dumps(decisions: Decisions, path: str | os.PathLike) -> str:
    """The file text of ``decisions`` in the format ``path``'s suffix names."""
    if _is_csv(Path(path)):
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(CSV_COLUMNS)
        for d in decisions.entries:
            writer.writerow([d.id, decisions.unit, d.decision, d.time, repr(d.score)])
        return buffer.getvalue()
    document = {
        "format": FORMAT,
        "version": 1,
        "unit": decisions.unit,
        "decisions": [
            {"id": d.id, "decision": d.decision, "time": d.time, "score": d.score}
            for d in decisions.entries
        ],
    }
    return json.dumps(document, indent=1) + "\n"


def save(decisions: Decisions, path: str | os.PathLike) -> None:
    """Replace ``path`` with ``decisions`` atomically and durably."""
    text = dumps(decisions, path).encode()
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        handle.write(text)
        handle.flush()
        # Renaming an unflushed file can leave an empty one after a crash of the machine.
        os.fsync(handle.fileno())


def _entry(raw: dict, where: str) -> Decision:
    decision = str(raw.get("decision", ""))
    if decision not in VERDICTS:
        raise DemoscrubError(f"{where}: decision {decision!r} is neither keep nor remove")
    if "id" not in raw or raw["id"] in (None, ""):
        raise DemoscrubError(f"{where}: no id")
    try:
        score = float(raw.get("score", math.nan))
    except (TypeError, ValueError) as exc:
        raise DemoscrubError(f"{where}: score {raw.get('score')!r} is not a number") from exc
    return Decision(str(raw["id"]), decision, str(raw.get("time", "")), score)


def _parse_csv(text: str, path: Path) -> Decisions:
    reader = csv.DictReader(io.StringIO(text))
    if not {"id", "decision"} <= set(reader.fieldnames or ()):
        raise DemoscrubError(f"{path}: expected the columns {', '.join(CSV_COLUMNS)}")
    rows = list(reader)
    units = {row.get("unit") or "demonstration" for row in rows}
    if len(units) > 1:
        raise DemoscrubError(f"{path}: verdicts on several units ({', '.join(sorted(units))})")
    unit = units.pop() if units else "demonstration"
    entries = [_entry(row, f"{path}: line {i}") for i, row in enumerate(rows, start=2)]
    return _unique(Decisions(unit, tuple(entries)), path)


def _unique(decisions: Decisions, path: Path) -> Decisions:
    seen: set[str] = set()
    for d in decisions.entries:
        if d.id in seen:
            raise DemoscrubError(f"{path}: the id {d.id!r} is judged twice")
        seen.add(d.id)
    return decisions


def load(path: str | os.PathLike) -> Decisions:
    """Read a decisions file written by :func:`save` (or by hand in the same form)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise DemoscrubError(f"{path}: cannot read the decisions: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise DemoscrubError(f"{path}: not a text file of decisions") from exc
    if _is_csv(path):
        return _parse_csv(text, path)
    try:
        document = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DemoscrubError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from exc
    if not isinstance(document, dict) or document.get("format") != FORMAT:
        raise DemoscrubError(f"{path}: not a decisions file of demoscrub review")
    raw = document.get("decisions")
    if not isinstance(raw, list) or not all(isinstance(r, dict) for r in raw):
        raise DemoscrubError(f"{path}: 'decisions' must be a list of objects")
    unit = str(document.get("unit", "demonstration"))
    entries = tuple(_entry(r, f"{path}: decision {i}") for i, r in enumerate(raw, start=1))
    return _unique(Decisions(unit, entries), path)
