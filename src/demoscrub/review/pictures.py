"""Pictures of what was recorded, drawn on demand and cached.

The Nao imitation layout (states: the key joints of :data:`~demoscrub.nao.keypoints.STATE_NAMES`,
actions: the eight arm angles) is drawn as the performer's skeleton beside the Nao posture of the
recorded angles and the posture the policy predicts (``robot/render.py``'s drawings). Any other
data is drawn as its action against the actions of its nearest neighbours in state space (key
joints alone, without the angles, as a skeleton beside that). An episode's per-frame scores are
a timeline with the flagged frames marked.
"""

from __future__ import annotations

import io
import threading
from collections import OrderedDict

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from demoscrub.data.demoset import DemoSet
from demoscrub.nao.keypoints import ARM_JOINTS, STATE_NAMES, Keypoints
from demoscrub.policies.nao_imitation import ACTION_NAMES
from demoscrub.review.items import ReviewSet
from demoscrub.robot.render import draw_nao, draw_performer

#: How many neighbours in state space the generic picture compares an action with.
NEIGHBOURS = 8
#: Pictures kept in memory (about 20 kB each).
CAPACITY = 512
DPI = 80


def layout_of(train: DemoSet) -> str:
    """``nao-imitation`` (key joints -> arm angles), ``keypoints`` (key joints, other actions)
    or ``generic``."""
    if list(train.state_names) != list(STATE_NAMES):
        return "generic"
    return "nao-imitation" if list(train.action_names) == list(ACTION_NAMES) else "keypoints"


def keypoints_of(state: np.ndarray) -> Keypoints:
    """The key joints of a state laid out as :data:`STATE_NAMES` (x, y of each arm joint)."""
    xy = np.asarray(state, dtype=float).reshape(len(ARM_JOINTS), 2)
    return Keypoints(xy, np.ones(len(ARM_JOINTS)), ARM_JOINTS)


def _title(ax, text: str) -> None:
    # Ids are the user's text: '$' must not switch matplotlib into mathtext.
    ax.set_title(text, parse_math=False, fontsize=9)


def posture_figure(
    state: np.ndarray, recorded: np.ndarray, predicted: np.ndarray | None, title: str
) -> Figure:
    """The performer's key joints, the Nao posture of ``recorded`` and that of ``predicted``."""
    panels = 2 + (predicted is not None)
    fig = Figure(figsize=(2.8 * panels, 3.0))
    axes = fig.subplots(1, panels, squeeze=False)[0]
    kp = keypoints_of(state)
    draw_performer(axes[0], kp.xy, kp.names, kp.confidence)
    _title(axes[0], "key joints")
    draw_nao(axes[1], recorded, "front")
    _title(axes[1], "recorded angles")
    if predicted is not None:
        draw_nao(axes[2], predicted, "front")
        _title(axes[2], "policy predicts")
    fig.suptitle(title, parse_math=False, fontsize=10)
    fig.tight_layout()
    return fig


def standardised(states: np.ndarray) -> np.ndarray:
    """States with each column scaled to unit spread, so no one unit dominates the distance."""
    states = np.asarray(states, dtype=np.float64)
    spread = states.std(axis=0)
    return (states - states.mean(axis=0)) / np.where(spread > 0, spread, 1.0)


def nearest(z: np.ndarray, row: int, k: int = NEIGHBOURS) -> np.ndarray:
    """The ``k`` rows of ``z`` nearest to ``row`` (itself left out), nearest first, ties by row."""
    distance = ((z - z[row]) ** 2).sum(axis=1)
    distance[row] = np.inf
    k = min(k, len(z) - 1)
    order = np.lexsort((np.arange(len(z)), distance))
    return order[:k]


def neighbours_figure(
    actions: np.ndarray,
    row: int,
    neighbours: np.ndarray,
    predicted: np.ndarray | None,
    action_names: list[str],
    title: str,
    state: np.ndarray | None = None,
) -> Figure:
    """Each action dimension: the neighbours' values (grey), this demonstration's (red) and the
    policy's prediction (blue); with ``state`` (key joints) the skeleton beside it."""
    panels = 1 + (state is not None)
    fig = Figure(figsize=(3.0 + 2.6 * panels, 3.0))
    axes = fig.subplots(1, panels, squeeze=False, width_ratios=[2] + [1] * (panels - 1))[0]
    ax = axes[0]
    dims = np.arange(actions.shape[1])
    # Deterministic spread of the grey dots so that equal values stay visible.
    jitter = np.linspace(-0.2, 0.2, max(len(neighbours), 1))
    for j, n in enumerate(neighbours):
        ax.plot(dims + jitter[j], actions[n], "o", color="0.6", ms=4,
                label="neighbours" if j == 0 else None)
    if predicted is not None:
        ax.plot(dims, predicted, "s", color="tab:blue", ms=6, mfc="none", label="policy")
    ax.plot(dims, actions[row], "X", color="tab:red", ms=8, label="this demonstration")
    short = [name.removeprefix("action.")[:12] for name in action_names]
    ax.set_xticks(dims, short, rotation=45 if len(dims) > 4 else 0, fontsize=7, ha="right")
    ax.set_ylabel("action")
    ax.legend(fontsize=7, loc="best")
    _title(ax, f"action against its {len(neighbours)} nearest neighbours in state space")
    if state is not None:
        kp = keypoints_of(state)
        draw_performer(axes[1], kp.xy, kp.names, kp.confidence)
        _title(axes[1], "key joints")
    fig.suptitle(title, parse_math=False, fontsize=10)
    fig.tight_layout()
    return fig


def timeline_figure(
    scores: np.ndarray, flagged: np.ndarray, current: int | None, title: str
) -> Figure:
    """Per-frame scores of one episode, flagged frames marked, the reviewed frame highlighted."""
    fig = Figure(figsize=(7.0, 2.2))
    ax = fig.subplots()
    frames = np.arange(len(scores))
    ax.axhline(0.0, color="0.7", lw=1)
    ax.plot(frames, scores, "-", color="0.4", lw=1)
    ax.plot(frames[~flagged], scores[~flagged], "o", color="0.4", ms=3)
    ax.plot(frames[flagged], scores[flagged], "v", color="tab:red", ms=6, label="flagged")
    if current is not None:
        ax.axvline(current, color="tab:blue", lw=1.5, label="this frame")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("frame")
    ax.set_ylabel("score")
    if flagged.any() or current is not None:
        ax.legend(fontsize=7, loc="best")
    _title(ax, title)
    fig.tight_layout()
    return fig


def png_bytes(fig: Figure) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI)
    return buffer.getvalue()


class Pictures:
    """The pictures of a review, drawn when first asked for and kept (least recently used out).

    ``predicted`` holds the policy's action for every training demonstration, or None."""

    KINDS = ("demonstration", "timeline")

    def __init__(
        self,
        review: ReviewSet,
        train: DemoSet,
        predicted: np.ndarray | None,
        capacity: int = CAPACITY,
    ) -> None:
        self.review, self.train, self.predicted = review, train, predicted
        self.layout = layout_of(train)
        self.capacity = capacity
        self._cache: OrderedDict[tuple[int, str], bytes] = OrderedDict()
        # Matplotlib's drawing is not thread-safe and the server draws in worker threads.
        self._lock = threading.Lock()
        self._z: np.ndarray | None = None

    def kinds(self, index: int) -> list[str]:
        """The pictures item ``index`` has."""
        return ["demonstration"] + (["timeline"] if self.train.episodes is not None else [])

    def png(self, index: int, kind: str) -> bytes:
        """The PNG of picture ``kind`` of item ``index`` (KeyError for one it does not have)."""
        if not 0 <= index < len(self.review.items) or kind not in self.kinds(index):
            raise KeyError((index, kind))
        key = (index, kind)
        with self._lock:
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key]
            fig = self._timeline(index) if kind == "timeline" else self._demonstration(index)
            data = png_bytes(fig)
            self._cache[key] = data
            if len(self._cache) > self.capacity:
                self._cache.popitem(last=False)
            return data

    def _row(self, index: int) -> int:
        """The frame drawn for an item: the demonstration, or an episode's most negative one."""
        rows = self.review.items[index].rows
        return int(rows[np.argmin(self.review.row_scores[rows])])

    def _demonstration(self, index: int) -> Figure:
        item, row = self.review.items[index], self._row(index)
        title = item.key if len(item.rows) == 1 else f"{item.key}, most negative frame"
        predicted = None if self.predicted is None else self.predicted[row]
        if self.layout == "nao-imitation":
            return posture_figure(self.train.states[row], self.train.actions[row], predicted,
                                  title)
        if self._z is None:
            self._z = standardised(self.train.states)
        state = self.train.states[row] if self.layout == "keypoints" else None
        return neighbours_figure(
            self.train.actions, row, nearest(self._z, row), predicted,
            list(self.train.action_names), title, state,
        )

    def _timeline(self, index: int) -> Figure:
        item, row = self.review.items[index], self._row(index)
        episodes = np.asarray(self.train.episodes)
        frames = np.flatnonzero(episodes == episodes[row])
        current = None if len(item.rows) > 1 else int(np.searchsorted(frames, row))
        return timeline_figure(
            self.review.row_scores[frames], self.review.flagged_rows[frames], current,
            f"episode {episodes[row]}: score per frame",
        )
