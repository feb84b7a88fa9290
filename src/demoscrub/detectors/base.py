"""What every detector is: a function from a derived policy, the training set and the reference set
to signed per-demonstration scores, with one options dataclass that is validated once."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, Protocol

import numpy as np

from demoscrub.data.demoset import DemoSet
from demoscrub.errors import DemoscrubError
from demoscrub.policies.io import TrainedPolicy


@dataclass
class Scores:
    """Signed scores of the training demonstrations: positive helpful, negative bad.

    With the ``paper`` detector the score is the influence I_n of eq. 11; the other detectors'
    scores keep its sign convention, so Algorithm 1, r and alpha apply unchanged. ``reasons``
    (``auto`` only) says per row why its choice removes it (``""`` where it keeps the row).
    """

    score: np.ndarray
    diagnostics: dict = field(default_factory=dict)
    reasons: np.ndarray | None = field(default=None, repr=False)

    @property
    def negative(self) -> np.ndarray:
        return self.score < 0


class ScoreFunction(Protocol):
    """The call every detector answers."""

    def __call__(
        self,
        policy: TrainedPolicy,
        train: DemoSet,
        reference: DemoSet,
        options: Any = None,
        *,
        seed: int = 0,
        quiet: bool = True,
    ) -> Scores: ...


@dataclass(frozen=True)
class Detector:
    """A detector by name: its score function and its options dataclass; ``needs_gradient`` when
    it differentiates the policy (a policy without gradients is refused)."""

    name: str
    score: ScoreFunction
    options: type
    summary: str
    needs_gradient: bool = False

    def make_options(self, given: dict[str, Any] | Any | None = None):
        """The options dataclass from keyword values; an option it does not have is refused."""
        if isinstance(given, self.options):
            return given
        given = dict(given or {})
        known = [f.name for f in fields(self.options)]
        unknown = [name for name in given if name not in known]
        if unknown:
            raise DemoscrubError(
                f"detector {self.name!r} has no option {unknown[0]!r}; its options are "
                f"{', '.join(known) or 'none'}"
            )
        return self.options(**given)


def positive(name: str, value: int | float) -> None:
    """Refuse a count or size that must be positive."""
    if not value > 0:
        raise DemoscrubError(f"{name} must be positive, got {value}")
