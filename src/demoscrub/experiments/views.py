"""Several camera views of each moment: one row per view, as multi-camera rigs record.

A capture of the benchmark is one moment seen by one camera. With ``views`` V > 1 every moment is
also seen by V - 1 further cameras: in ``sessions`` and ``mocap`` V - 1 more fixed cameras of the
session, in ``iid`` V - 1 more cameras of the demonstration's own. Each view is one row with its
own detected keypoints; all views of a moment share the action the demonstrator recorded for it.
An error of the whole moment (another behaviour, a mirror, a lag, a careless or offset
demonstrator) is in every view; an error of one image (a glitch, a left/right swap, a snapped
joint) is in one view only, the others recording the moment correctly. The views of a moment are
consecutive rows in a seeded random order, so the erroneous view is at no fixed place.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from demoscrub.errors import DemoscrubError
from demoscrub.experiments.performer import Body, observe, sample_cameras

#: The most views a moment can have.
MAX_VIEWS = 64
#: Error kinds in one image: only the view that shows them is misleading.
ONE_IMAGE_KINDS = frozenset({"glitch", "swap", "snap"})


def check_views(views: int) -> int:
    """``views`` if it is a whole number of views in 1 .. :data:`MAX_VIEWS`."""
    if isinstance(views, bool) or int(views) != views or not 1 <= views <= MAX_VIEWS:
        raise DemoscrubError(f"views must be a whole number from 1 to {MAX_VIEWS}, got {views}")
    return int(views)


class Views(NamedTuple):
    """Rows of the multi-view set: ``moment`` [n V] the capture each row shows, ``source`` [n V]
    0 for the capture's own view and k for the k-th further view, ``states`` [n, V - 1, 12] the
    further views' keypoints."""

    moment: np.ndarray
    source: np.ndarray
    states: np.ndarray

    def of(self, own: np.ndarray) -> np.ndarray:
        """Every row's state [n V, 12], ``own`` [n, 12] for the captures' own views."""
        further = self.states[self.moment, np.maximum(self.source - 1, 0)]
        return np.where((self.source == 0)[:, None], own[self.moment], further)


def film_views(
    angles: np.ndarray,
    body: Body,
    performer: np.ndarray | None,
    views: int,
    rng: np.random.Generator,
) -> Views:
    """The V - 1 further views of every capture of ``angles`` [n, 8] shown by ``body``: cameras of
    its ``performer``'s session (of its own when ``performer`` is None), in a random order among
    its own view."""
    n, further = len(angles), views - 1
    session = (np.arange(n) if performer is None
               else np.unique(performer, return_inverse=True)[1])
    cameras = sample_cameras((session.max() + 1 if n else 0) * further, rng)
    which = (session[:, None] * further + np.arange(further)[None]).reshape(-1)
    repeated = np.repeat(np.arange(n), further)
    states = observe(angles[repeated], body.take(repeated), cameras.take(which), rng)
    order = np.argsort(rng.random((n, views)), axis=1)
    return Views(np.repeat(np.arange(n), views), order.reshape(-1),
                 states.reshape(n, further, -1))


def shown(views: Views, kind: np.ndarray) -> np.ndarray:
    """Whether each row [n V] shows its moment's error of ``kind`` [n] (``""`` when clean): every
    view shows an error of the moment, only the capture's own view an error of one image."""
    return (views.source == 0) | ~np.isin(kind, list(ONE_IMAGE_KINDS))[views.moment]
