"""Policies without gradients: scikit-learn-style regressors derived, saved, loaded, evaluated and
scored by the detectors that need only fit and predict."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from conftest import make_sets
from sklearn.ensemble import GradientBoostingRegressor
from sklearn.metrics import roc_auc_score
from sklearn.multioutput import MultiOutputRegressor

from demoscrub.cli.main import cli
from demoscrub.data.demoset import DemoSet
from demoscrub.data.io import write_demoset
from demoscrub.detectors import detect
from demoscrub.errors import DemoscrubError
from demoscrub.metrics import action_mse
from demoscrub.nao.keypoints import STATE_NAMES
from demoscrub.nao.limits import PAPER_LIMITS
from demoscrub.policies.estimators import EstimatorModel, fit_estimator, resolve_class
from demoscrub.policies.fit import fit_policy
from demoscrub.policies.io import load_policy, save_policy
from demoscrub.policies.nao_imitation import ACTION_NAMES

RIDGE = "sklearn:sklearn.linear_model.Ridge"
ESTIMATOR_POLICIES = ("knn", "forest", "gbr", "gp", RIDGE)


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


@pytest.fixture
def files(tmp_path):
    train, ref, _ = make_sets(n_train=120, n_ref=40, seed=3)
    write_demoset(train, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")
    return tmp_path


@pytest.mark.parametrize("weights", ["uniform", "distance"])
def test_the_knn_policy_is_the_weighted_mean_of_the_k_nearest_in_standardised_states(weights):
    train, ref, _ = make_sets(n_train=80, n_ref=15, seed=1)
    states = train.states * np.array([1.0, 100.0, 0.01, 5.0])  # units must not choose neighbours
    points = ref.states * np.array([1.0, 100.0, 0.01, 5.0])
    model, _ = fit_estimator(
        "knn", states, train.actions, {"n_neighbors": 4, "weights": weights}
    )
    scale = states.std(axis=0)
    distance = np.linalg.norm((points[:, None] - states[None]) / scale, axis=-1)
    nearest = np.argsort(distance, axis=1)[:, :4]
    w = np.ones_like(nearest, dtype=float)
    if weights == "distance":
        w = 1 / np.take_along_axis(distance, nearest, axis=1)
    expected = (w[..., None] * train.actions[nearest]).sum(1) / w.sum(1, keepdims=True)
    np.testing.assert_allclose(model.predict(points), expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", ESTIMATOR_POLICIES)
def test_every_estimator_policy_round_trips_through_save_and_load(tmp_path, name):
    train, ref, _ = make_sets(n_train=100, n_ref=30, seed=4)
    policy, report = fit_policy(train, name, seed=3)
    path = tmp_path / "policy.joblib"
    save_policy(policy, path)
    loaded = load_policy(path)
    np.testing.assert_array_equal(loaded.predict(ref.states), policy.predict(ref.states))
    assert (loaded.state_names, loaded.action_names) == (policy.state_names, policy.action_names)
    assert loaded.module.config() == policy.module.config()
    assert loaded.info["fit"]["train_loss"] == report.train_loss
    assert not loaded.differentiable
    # The loaded model re-fits as the saved one does: same class, parameters, seed, scaling.
    refit = loaded.module.refitted(train.states[:60], train.actions[:60])
    again = policy.module.refitted(train.states[:60], train.actions[:60])
    np.testing.assert_array_equal(refit.predict(ref.states), again.predict(ref.states))


@pytest.mark.parametrize("name", ESTIMATOR_POLICIES)
def test_every_estimator_policy_trains_and_evaluates_on_the_command_line(files, name):
    result = run("train", files / "train.csv", "--policy", name, "--out", files / "p.joblib",
                 "--json", "-q")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["derivation"]["n_train"] == 120
    result = run("evaluate", files / "p.joblib", files / "ref.csv", "--json")
    assert result.exit_code == 0, result.output
    policy = load_policy(files / "p.joblib")
    ref = make_sets(n_train=120, n_ref=40, seed=3)[1]
    assert json.loads(result.stdout)["mse"] == pytest.approx(
        action_mse(policy.predict(ref.states), ref.actions), rel=1e-12
    )


def test_an_estimator_without_several_outputs_fits_one_per_action_with_the_seed():
    train, ref, _ = make_sets(n_train=100, n_ref=20, seed=5)
    model, _ = fit_estimator("gbr", train.states, train.actions, {"n_estimators": 20}, seed=7)
    assert isinstance(model.estimator_, MultiOutputRegressor)
    x = (train.states - model.state_mean_) / model.state_scale_
    for j in range(train.action_dim):
        alone = GradientBoostingRegressor(n_estimators=20, random_state=7).fit(
            x, train.actions[:, j]
        )
        np.testing.assert_allclose(
            model.predict(ref.states)[:, j],
            alone.predict((ref.states - model.state_mean_) / model.state_scale_),
        )


def test_every_random_choice_takes_the_seed():
    train, ref, _ = make_sets(n_train=100, n_ref=20, seed=6)
    first = fit_policy(train, "forest", seed=0)[0].predict(ref.states)
    again = fit_policy(train, "forest", seed=0)[0].predict(ref.states)
    other = fit_policy(train, "forest", seed=1)[0].predict(ref.states)
    np.testing.assert_array_equal(first, again)
    assert not np.allclose(first, other)


@pytest.mark.parametrize("name", ["forest", "knn"])
def test_an_estimator_fits_on_torchs_threads_and_gives_the_same_policy_on_any_number(
    name, monkeypatch
):
    train, ref, _ = make_sets(n_train=200, n_ref=20, seed=8)
    cls = resolve_class(name)
    fitted_on, original = [], cls.fit

    def fit(self, *args, **kwargs):
        fitted_on.append(self.n_jobs)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(cls, "fit", fit)
    before = torch.get_num_threads()
    predicted = {}
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            model, _ = fit_estimator(name, train.states, train.actions, {}, seed=3)
            assert "n_jobs" not in model.config()["params"]  # a saved policy names no threads
            predicted[threads] = model.predict(ref.states)
    finally:
        torch.set_num_threads(before)
    assert fitted_on == [1, 2]
    np.testing.assert_array_equal(predicted[1], predicted[2])  # bit for bit
    given, _ = fit_estimator(name, train.states, train.actions, {"n_jobs": 3}, seed=3)
    assert fitted_on[-1] == 3 and given.estimator_.n_jobs == 3


def nao_set(n: int, seed: int) -> DemoSet:
    """Key joints around a performer facing the camera, angles a function of the arm pose; the
    first angle often beyond the paper's limits."""
    rng = np.random.default_rng(seed)
    base = np.array([380, 200, 260, 200, 450, 200, 190, 200, 520, 200, 120, 200], float)
    states = base + rng.normal(scale=25.0, size=(n, 12))
    actions = np.tanh((states - base) / 50.0) @ rng.normal(size=(12, 8))
    actions[:, 0] = 3.0 + actions[:, 0]
    return DemoSet(states, actions, list(STATE_NAMES), list(ACTION_NAMES), source="nao")


def test_on_the_nao_layout_an_estimator_reads_the_shoulder_frame_and_gets_the_paper_filter():
    train = nao_set(150, seed=0)
    policy, _ = fit_policy(train, "knn", seed=0)
    assert policy.module.features == "nao-keypoints"
    states = nao_set(20, seed=1).states
    joints = states.reshape(-1, 6, 2)
    turn = np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    moved = (2.5 * joints @ turn.T + np.array([40.0, -70.0])).reshape(-1, 12)
    np.testing.assert_allclose(policy.predict(moved), policy.predict(states), atol=1e-9)
    raw = policy.predict(states, filtered=False)
    assert (raw[:, 0] > PAPER_LIMITS[0, 1]).any()
    np.testing.assert_array_equal(
        policy.predict(states), np.clip(raw, PAPER_LIMITS[:, 0], PAPER_LIMITS[:, 1])
    )


def test_imitate_drives_the_simulated_nao_with_a_forest(tmp_path):
    from test_robot_imitation import ARMS_OUT, write_openpose

    write_demoset(nao_set(150, seed=2), tmp_path / "train.csv")
    result = run("train", tmp_path / "train.csv", "--policy", "forest", "--out",
                 tmp_path / "forest.joblib", "-q")
    assert result.exit_code == 0, result.output
    write_openpose(tmp_path / "clip", [ARMS_OUT, ARMS_OUT])
    result = run("imitate", "--policy", tmp_path / "forest.joblib", tmp_path / "clip",
                 "--robot", "sim", "--settle", "0", "--quiet")
    assert result.exit_code == 0, result.output
    assert "2 frames, 2 commands sent" in result.output


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ("{n_neighbors: 3}", "--policy-params: not JSON"),
        ("[3]", "--policy-params: expected a JSON object"),
        ('{"k": 3}', "--policy knn: no parameter 'k'; its parameters are n_neighbors"),
        ('{"n_neighbors": -1}', "--policy knn: fit failed: The 'n_neighbors' parameter"),
    ],
)
def test_bad_policy_params_are_one_line_and_exit_2(files, params, message):
    result = run("train", files / "train.csv", "--policy", "knn", "--policy-params", params,
                 "--out", files / "p.joblib")
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit), result.output
    [line] = result.stderr.splitlines()
    assert line.startswith(f"demoscrub: error: {message}")
    assert not (files / "p.joblib").exists()


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("sklearn:sklearn.linear_model.LogisticRegression", "is not a regressor (scikit-learn "
         "says it is a classifier)"),
        ("sklearn:sklearn.preprocessing.StandardScaler", "is not a regressor (no fit and "
         "predict)"),
        ("sklearn:no_such_package.models.Regressor", "cannot import no_such_package.models"),
        ("sklearn:sklearn.linear_model.NoSuchRegressor", "sklearn.linear_model has no class "
         "NoSuchRegressor"),
        ("sklearn:Ridge", "expected sklearn:package.module.Class"),
    ],
)
def test_a_class_that_is_no_regressor_or_cannot_be_found_is_one_line_and_exit_2(
    files, spec, message
):
    result = run("train", files / "train.csv", "--policy", spec, "--out", files / "p.joblib")
    assert result.exit_code == 2 and isinstance(result.exception, SystemExit), result.output
    [line] = result.stderr.splitlines()
    assert line.startswith(f"demoscrub: error: --policy {spec}: ") and message in line


@pytest.mark.parametrize(
    ("args", "out", "message"),
    [
        (["--policy", "forest", "--l2", "0.1"], "p.joblib", "--l2 does not apply to --policy "
         "forest"),
        (["--policy", "mlp", "--policy-params", "{}"], "p.pt", "--policy-params applies to the "
         "estimator policies"),
        (["--policy", "forest"], "p.pt", "a forest policy is saved as a .joblib file"),
    ],
)
def test_options_that_do_not_fit_the_policy_are_refused_in_one_line(files, args, out, message):
    result = run("train", files / "train.csv", *args, "--out", files / out)
    assert result.exit_code == 2, result.output
    [line] = result.stderr.splitlines()
    assert message in line


def test_a_damaged_estimator_policy_file_is_one_line(files):
    (files / "bad.joblib").write_bytes(b"not a pickle at all")
    result = run("evaluate", files / "bad.joblib", files / "ref.csv")
    assert result.exit_code == 2
    [line] = result.stderr.splitlines()
    assert "bad.joblib: not a demoscrub policy file" in line


def test_the_paper_detector_refuses_a_policy_without_gradients_in_one_line(files):
    result = run("influence", files / "train.csv", files / "ref.csv", "--policy", "forest",
                 "--detector", "paper", "--out", files / "i.csv", "-q")
    assert result.exit_code == 2, result.output
    [line] = result.stderr.splitlines()
    assert line.startswith(
        "demoscrub: error: --detector paper needs a differentiable policy and forest has no "
        "gradient; use one of residual, refit-residual, cv-residual"
    )
    assert "knn-shapley" in line and "loo" in line and "auto" in line
    assert not (files / "i.csv").exists()
    policy, _ = fit_policy(make_sets(n_train=50, n_ref=20)[0], "knn")
    with pytest.raises(DemoscrubError, match="influence functions need a differentiable policy"):
        from demoscrub.detectors.paper import compute_influence

        compute_influence(policy, *make_sets(n_train=50, n_ref=20)[:2])


@pytest.mark.parametrize(
    "detector", ["residual", "refit-residual", "cv-residual", "cv-combined", "auto"]
)
def test_the_residual_detectors_find_planted_glitches_with_a_forest(detector):
    train, ref, bad = make_sets(n_train=300, n_ref=100, seed=0)
    policy, _ = fit_policy(train, "forest", seed=0)
    scores = detect(detector, policy, train, ref, seed=0).score
    misleading = np.zeros(len(train), bool)
    misleading[bad] = True
    assert roc_auc_score(misleading, -scores) >= 0.95


def test_an_estimator_refit_keeps_the_standardisation_and_leaves_the_policy_alone():
    train, ref, _ = make_sets(n_train=100, n_ref=20, seed=8)
    model = EstimatorModel("knn", 4, 3).fit(train.states, train.actions)
    before = model.predict(ref.states)
    refit = model.refitted(train.states[:50], train.actions[:50])
    np.testing.assert_array_equal(refit.state_scale_, model.state_scale_)
    np.testing.assert_array_equal(model.predict(ref.states), before)
    assert not np.allclose(refit.predict(ref.states), before)
