"""Every registered detector: a signed score per demonstration, selectable by name."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_sets

from demoscrub.detectors.registry import DEFAULT_DETECTOR, DETECTORS, detect
from demoscrub.errors import DemoscrubError
from demoscrub.handling import negative_proportion
from demoscrub.pipeline import clean, fit_policy


@pytest.fixture(scope="module")
def misled():
    train, ref, bad = make_sets(n_train=240, bad_frac=0.1, seed=6)
    policy, _ = fit_policy(train, "linear")
    return policy, train, ref, np.isin(np.arange(len(train)), bad)


#: Detectors of any layout that judge single rows (cv-episode judges whole episodes,
#: tests/test_detectors_pooled; loo too when there are episodes, tests/test_detectors_loo;
#: kinematic and sides need the Nao layout, tests/test_detectors_kinematic and
#: tests/test_detectors_sides; temporal finds only a lag,
#: tests/test_detectors_temporal; jitter judges whole episodes, tests/test_detectors_jitter;
#: views and cv-moment need several views of a moment,
#: tests/test_views).
GENERIC = [n for n in DETECTORS
           if n not in ("cv-episode", "loo", "kinematic", "sides", "temporal", "jitter", "views",
                        "cv-moment")]


@pytest.mark.parametrize("name", GENERIC)
def test_bad_demonstrations_score_negative_and_good_ones_positive(misled, name):
    policy, train, ref, misleading = misled
    result = detect(name, policy, train, ref, batch_size=64)
    assert result.score.shape == (len(train),)
    assert np.isfinite(result.score).all()
    assert result.diagnostics["detector"] == name
    assert np.mean(result.score[misleading] < 0) >= 0.9
    assert np.median(result.score[~misleading]) > 0


@pytest.mark.parametrize("name", [n for n in DETECTORS if n != "paper"])
def test_an_option_a_detector_does_not_have_is_refused_not_dropped(misled, name):
    """Refused before any work, whatever the layout."""
    policy, train, ref, _ = misled
    with pytest.raises(DemoscrubError, match=f"detector '{name}' has no option 'damping'"):
        detect(name, policy, train, ref, damping=1e-3)


@pytest.mark.parametrize(
    ("name", "options", "message"),
    [
        ("cv-residual", {"folds": 1}, "folds must be at least 2"),
        ("refit-residual", {"rounds": 0}, "rounds must be positive"),
        ("residual", {"batch_size": 0}, "batch_size must be positive"),
        ("paper", {"solver": "magic"}, "unknown solver 'magic'"),
        ("paper", {"curvature": "flat"}, "unknown curvature 'flat'"),
    ],
)
def test_detector_options_are_validated_once_before_any_work(misled, name, options, message):
    policy, train, ref, _ = misled
    with pytest.raises(DemoscrubError, match=message):
        detect(name, policy, train, ref, **options)


def test_only_the_cross_validation_depends_on_the_seed(misled):
    """The seed deals the folds (and seeds cv-forest's trees); the other detectors make no
    random choice (the paper's takes no seed)."""
    policy, train, ref, _ = misled
    # auto's seeds split the reference set; test_detectors_select checks it is reproducible.
    for name in [n for n in GENERIC if n not in ("paper", "auto")]:
        one = detect(name, policy, train, ref, seed=0).score
        two = detect(name, policy, train, ref, seed=7).score
        seeded = {"cv-residual", "cv-episode", "cv-combined", "cv-forest"}
        assert np.array_equal(one, two) == (name not in seeded), name


def test_paper_r_is_one_half_at_an_unregularised_minimum(misled):
    """At a minimum without ridge the training gradients sum to zero, and so do the influences:
    eq. 12 then gives r = 1/2 whatever the data (docs/detectors.md, Algorithm 1)."""
    policy, train, ref, _ = misled
    influence = detect("paper", policy, train, ref, solver="direct", damping=0.0).score
    assert abs(influence.sum()) < 1e-9 * np.abs(influence).sum()
    assert negative_proportion(influence) == pytest.approx(0.5, abs=1e-9)


def test_default_detector_is_registered_and_used_by_clean(misled):
    policy, train, ref, _ = misled
    assert DEFAULT_DETECTOR in DETECTORS
    outcome = clean(train, ref, policy)
    assert outcome.scores.diagnostics["detector"] == DEFAULT_DETECTOR


def test_unknown_detector_is_a_user_error(misled):
    policy, train, ref, _ = misled
    with pytest.raises(DemoscrubError, match="unknown detector 'nope'.*refit-residual"):
        detect("nope", policy, train, ref)
