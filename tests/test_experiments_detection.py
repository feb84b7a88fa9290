"""The detection study: quality measures, the table's invariants, and the leave-one-out check."""

from __future__ import annotations

import numpy as np
import pytest

from demoscrub.experiments.detection import (
    detector_table,
    influence_explanation,
    leave_one_out_sample,
    synthetic_table,
)


def test_leave_one_out_sample_is_half_misleading_distinct_and_seeded():
    misleading = np.zeros(100, dtype=bool)
    misleading[::10] = True
    sample = leave_one_out_sample(misleading, 8, seed=3)
    assert len(set(sample)) == 8 and misleading[sample].sum() == 4
    np.testing.assert_array_equal(sample, leave_one_out_sample(misleading, 8, seed=3))


@pytest.fixture(scope="module")
def table():
    return detector_table(regimes=("sessions",), shares=(0.32,), small=True, policy="linear")


def test_table_has_a_row_per_detector_with_consistent_counts(table):
    assert list(table["detector"]) == [
        "paper", "residual", "refit-residual", "cv-residual", "cv-combined", "cv-forest",
        "kinematic", "knn-shapley", "auto",
    ]
    assert (table["misleading_removed"] <= table["n_removed"]).all()
    assert (table["misleading_removed"] <= table["n_misleading"]).all()
    assert (table["n_misleading"] == round(0.32 * 720)).all()
    for column in ("pcr_before", "pcr_after", "pcr_oracle"):
        assert table[column].between(0, 100).all()
    assert table["auroc"].between(0, 1).all() and table["r"].between(0, 1).all()
    # Shared by every detector of one training set.
    assert table["pcr_oracle"].nunique() == 1 and table["pcr_before"].nunique() == 1


def test_table_is_deterministic(table):
    """The same rows removed and the same figures; floating-point sums may differ in their last
    bits when the tests before this one leave another thread count to reduce them with."""
    again = detector_table(regimes=("sessions",), shares=(0.32,), small=True, policy="linear")
    timing = ["seconds", "derive_seconds"]
    first, second = table.drop(columns=timing), again.drop(columns=timing)
    assert list(first.columns) == list(second.columns)
    for column in first.columns:
        a, b = first[column].to_numpy(), second[column].to_numpy()
        if first[column].dtype.kind == "f":
            np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12, err_msg=column)
        else:
            np.testing.assert_array_equal(b, a, err_msg=column)


def test_clean_training_set_has_no_oracle_to_beat():
    table = detector_table(regimes=("iid",), shares=(0.0,), detectors=("residual",), small=True,
                           policy="linear")
    row = table.iloc[0]
    assert row["n_misleading"] == 0 and row["misleading_removed"] == 0
    assert row["auroc"] is None and row["pcr_oracle"] == row["pcr_before"]


def test_unknown_detector_is_refused():
    with pytest.raises(ValueError, match="unknown detectors"):
        detector_table(detectors=("paper", "nope"), small=True)


def test_linear_influence_tracks_leave_one_out_retraining():
    """For least squares, retraining is exact; the damped first-order influence must track it."""
    result = influence_explanation("iid", 0.08, sample_size=10, small=True, policy="linear")
    assert len(result["loo"]) == 10 and result["loo"]["misleading"].sum() == 5
    assert result["pearson"] >= 0.9 and result["sign_agreement"] >= 0.8
    assert result["group_actual"] < 0


def test_synthetic_table_scores_each_detector_on_each_set():
    table = synthetic_table(cases=((100, 0.1, 0), (150, 0.2, 1)),
                            detectors=("residual", "cv-residual"), policy="linear")
    assert list(table["detector"]) == ["residual", "cv-residual"] * 2
    assert list(table["n_train"]) == [100, 100, 150, 150]
    # A linear policy cannot fit a misleading demonstration: every residual detector finds them.
    assert (table["auroc"] >= 0.95).all()
    assert table["precision_at_n_misleading"].between(0, 1).all()
