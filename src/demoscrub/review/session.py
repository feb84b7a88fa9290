"""One review in progress: the ranked items, their pictures and the teacher's verdicts, saved to
the decisions file after every change (the state the web shell serves)."""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from demoscrub.data import decisions as decisions_file
from demoscrub.data.decisions import Decision, Decisions
from demoscrub.data.demoset import DemoSet
from demoscrub.review.items import ReviewSet
from demoscrub.review.pictures import Pictures


class DecisionStore:
    """The verdicts of a review and the file they live in; safe to call from several threads.

    An existing file is read and continued (its unit and ids must match the review); every
    change replaces the file atomically before it is reported done."""

    def __init__(self, path: str | os.PathLike, review: ReviewSet) -> None:
        self.path = Path(path)
        self._index = review.index_of()
        self._lock = threading.Lock()
        if self.path.exists():
            loaded = decisions_file.load(self.path)
            loaded.masks(self._index, review.unit, str(self.path))
            self.decisions = loaded
        else:
            self.decisions = Decisions(review.unit)
        # Undo walks back over this session's changes, then over the file's verdicts, newest
        # first, each back to pending.
        self._undo: list[tuple[str, Decision | None]] = [
            (d.id, None) for d in self.decisions.entries
        ]

    def verdicts(self) -> dict[str, str]:
        with self._lock:
            return self.decisions.verdicts()

    def decide(self, key: str, decision: str, score: float) -> None:
        with self._lock:
            earlier = next((d for d in self.decisions.entries if d.id == key), None)
            updated = self.decisions.decide(key, decision, score)
            decisions_file.save(updated, self.path)
            self.decisions = updated
            self._undo.append((key, earlier))

    def undo(self) -> str | None:
        """Take back the newest change; returns the key it concerned (None: nothing to undo)."""
        with self._lock:
            while self._undo:
                key, earlier = self._undo.pop()
                updated = self.decisions.restore(earlier, key)
                if updated == self.decisions:
                    continue
                decisions_file.save(updated, self.path)
                self.decisions = updated
                return key
            return None


@dataclass
class ReviewSession:
    """Everything one served review needs."""

    review: ReviewSet
    train: DemoSet
    store: DecisionStore
    pictures: Pictures
    #: Shown in the page's head: what was scored, from which files.
    sources: dict[str, str] = field(default_factory=dict)

    def item(self, index: int) -> dict:
        """A plain description of item ``index`` for the page (IndexError past the end)."""
        if not 0 <= index < len(self.review.items):
            raise IndexError(index)
        item = self.review.items[index]
        row = int(item.rows[np.argmin(self.review.row_scores[item.rows])])
        names = [*self.train.state_names, *self.train.action_names]
        values = [*self.train.states[row], *self.train.actions[row]]
        verdict = self.store.verdicts().get(item.key, "")
        return {
            "index": index,
            "id": item.key,
            "score": item.score,
            "proposed": item.proposed,
            "why": item.why,
            "episode": item.episode,
            "rows": len(item.rows),
            "row": row,
            "decision": verdict,
            "columns": [[str(n), float(v)] for n, v in zip(names, values, strict=True)],
            "pictures": self.pictures.kinds(index),
        }

    def progress(self) -> dict:
        return {"reviewed": len(self.store.verdicts()), "total": len(self.review.items)}

