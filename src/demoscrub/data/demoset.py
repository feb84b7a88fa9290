"""A set of demonstrations: states [N, d] and the actions [N, k] a human showed for them."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from demoscrub.errors import DemoscrubError


def show(value) -> str:
    """A cell value as a user wrote it: ``nan``, ``1e+308`` or ``'abc'``, never
    ``np.float64(nan)``."""
    if isinstance(value, np.generic):
        value = value.item()
    return repr(value) if isinstance(value, str) else str(value)


def locate(row: int, lines: np.ndarray | None) -> str:
    """Where a row is in its file: ``line L`` when the file lines are known, else ``row R``."""
    return f"row {int(row)}" if lines is None else f"line {int(lines[row])}"


def _names(names: list[str]) -> str:
    return ", ".join(repr(n) for n in names) if names else "none"


@dataclass
class DemoSet:
    """Demonstrations z_n = (s_n, a_n), n = 1..N.

    Parameters
    ----------
    states, actions
        Float arrays [N, d] and [N, k].
    state_names, action_names
        Column names of the state and action dimensions.
    ids, episodes
        Optional per-demonstration identifiers and episode (trajectory) labels.
    extra
        Any other columns of the source file, kept so that written sets lose nothing.
    source
        Where the set was read from, for error messages.
    lines
        The line of the source file each demonstration was read from (text files), so that
        messages name the line a user sees in an editor; without it they name the 0-based row.
    layout
        The layout it was read from: ``table``, or the episodic data set formats ``robomimic``,
        ``lerobot``, ``minari`` (whose tools keep or drop whole episodes).
    """

    states: np.ndarray
    actions: np.ndarray
    state_names: list[str] = field(default_factory=list)
    action_names: list[str] = field(default_factory=list)
    ids: np.ndarray | None = None
    episodes: np.ndarray | None = None
    extra: pd.DataFrame | None = None
    source: str = "<memory>"
    lines: np.ndarray | None = None
    layout: str = "table"

    def __post_init__(self) -> None:
        self.states = np.asarray(self.states, dtype=np.float64)
        self.actions = np.asarray(self.actions, dtype=np.float64)
        if self.states.ndim == 1:
            self.states = self.states[:, None]
        if self.actions.ndim == 1:
            self.actions = self.actions[:, None]
        if self.states.ndim != 2 or self.actions.ndim != 2:
            raise DemoscrubError(f"{self.source}: states and actions must be 2-D arrays")
        if len(self.states) != len(self.actions):
            raise DemoscrubError(
                f"{self.source}: {len(self.states)} states but {len(self.actions)} actions"
            )
        if not self.state_names:
            self.state_names = [f"state.{i}" for i in range(self.states.shape[1])]
        if not self.action_names:
            self.action_names = [f"action.{i}" for i in range(self.actions.shape[1])]
        for label, arr in (("ids", self.ids), ("episodes", self.episodes), ("lines", self.lines)):
            if arr is not None and len(arr) != len(self):
                raise DemoscrubError(
                    f"{self.source}: {label} has {len(arr)} entries, expected {len(self)}"
                )
        if self.ids is not None:
            self.ids = np.asarray(self.ids)
            values, counts = np.unique(self.ids, return_counts=True)
            if (counts > 1).any():
                dup = values[counts > 1][0]
                first, again = np.flatnonzero(self.ids == dup)[:2]
                raise DemoscrubError(
                    f"{self.source}: {self.where(again)}: duplicate id {show(dup)} (first at "
                    f"{self.where(first)})"
                )
        if self.episodes is not None:
            self.episodes = np.asarray(self.episodes)
        self.validate_finite()

    def where(self, row: int) -> str:
        """Where demonstration ``row`` is in the source: ``line L`` or ``row R`` (0-based)."""
        return locate(row, self.lines)

    def __len__(self) -> int:
        return len(self.states)

    @property
    def state_dim(self) -> int:
        return self.states.shape[1]

    @property
    def action_dim(self) -> int:
        return self.actions.shape[1]

    def validate_finite(self) -> None:
        """Raise naming the first row and column holding NaN or an infinite value."""
        for values, names in ((self.states, self.state_names), (self.actions, self.action_names)):
            bad = ~np.isfinite(values)
            if bad.any():
                row, col = np.argwhere(bad)[0]
                raise DemoscrubError(
                    f"{self.source}: {self.where(row)}, column {names[col]!r}: "
                    f"{show(values[row, col])} is not a finite number"
                )

    def subset(self, rows: np.ndarray) -> DemoSet:
        """The demonstrations at ``rows`` (indices or a boolean mask), in that order."""
        rows = np.asarray(rows)
        if rows.dtype == bool:
            rows = np.flatnonzero(rows)
        return DemoSet(
            states=self.states[rows],
            actions=self.actions[rows],
            state_names=list(self.state_names),
            action_names=list(self.action_names),
            ids=None if self.ids is None else self.ids[rows],
            episodes=None if self.episodes is None else self.episodes[rows],
            extra=None if self.extra is None else self.extra.iloc[rows].reset_index(drop=True),
            source=self.source,
            lines=None if self.lines is None else self.lines[rows],
            layout=self.layout,
        )

    def aligned(self, state_names: list[str], action_names: list[str], contract: str) -> DemoSet:
        """This set with its columns in the order of ``state_names`` and ``action_names``.

        Columns are matched by name, never by position: a set holding other names is refused
        with a message naming the missing and the extra ones (``contract`` says whose names they
        are, e.g. the training set's).
        """
        for kind, ours, theirs in (
            ("state", self.state_names, state_names),
            ("action", self.action_names, action_names),
        ):
            missing = [n for n in theirs if n not in ours]
            extra = [n for n in ours if n not in theirs]
            if missing or extra:
                raise DemoscrubError(
                    f"{self.source}: its {kind} columns are not those of {contract}: "
                    f"missing {_names(missing)}, extra {_names(extra)}"
                )
        if list(self.state_names) == list(state_names) and list(self.action_names) == list(
            action_names
        ):
            return self
        s = [self.state_names.index(n) for n in state_names]
        a = [self.action_names.index(n) for n in action_names]
        return DemoSet(
            self.states[:, s], self.actions[:, a], list(state_names), list(action_names),
            self.ids, self.episodes, self.extra, self.source, self.lines, self.layout,
        )

    def check_compatible(self, other: DemoSet) -> DemoSet:
        """``other`` (e.g. Z_ref for Z_tr) with its columns matched to these by name."""
        return other.aligned(self.state_names, self.action_names, f"{self.source}")

    def to_frame(self) -> pd.DataFrame:
        """All columns as one table: id, episode, the states, the actions, then any extras."""
        columns: dict[str, np.ndarray] = {}
        if self.ids is not None:
            columns["id"] = self.ids
        if self.episodes is not None:
            columns["episode"] = self.episodes
        for j, name in enumerate(self.state_names):
            columns[name] = self.states[:, j]
        for j, name in enumerate(self.action_names):
            columns[name] = self.actions[:, j]
        frame = pd.DataFrame(columns)
        if self.extra is not None and len(self.extra.columns):
            frame = pd.concat([frame, self.extra.reset_index(drop=True)], axis=1)
        return frame

    def labels(self, group_by: str | None) -> np.ndarray:
        """Group label per demonstration: the episode column, or each row its own group."""
        if group_by is None:
            return np.arange(len(self))
        if group_by == "episode":
            if self.episodes is None:
                raise DemoscrubError(f"{self.source}: --group-by episode needs an 'episode' column")
            return self.episodes
        raise DemoscrubError(f"unknown grouping {group_by!r}; expected 'episode'")
