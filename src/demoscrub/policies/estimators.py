"""Policies without gradients: a scikit-learn-style regressor as the policy model pi: s -> a.

Any class with ``fit(X, Y)`` and ``predict(X)`` derives a policy: by name (``knn``, ``forest``,
``gbr``, ``gp``, each with the defaults of :data:`ESTIMATOR_POLICIES`) or as
``sklearn:package.module.Class`` with its constructor's parameters. The model standardises the
states as the networks do (training mean and standard deviation, kept by every re-fit), so k-NN
distances and GP length scales do not depend on the columns' units; on the Nao imitation layout
it reads the shoulder-normalised key joints of the ``nao-imitation`` policy instead
(``features="nao-keypoints"``). An estimator without several outputs of its own (gradient
boosting) predicts the actions through ``MultiOutputRegressor``, one fit per action. Every random
choice takes the policy's seed as ``random_state``. An estimator with an ``n_jobs`` parameter
that was not given one is fitted on as many threads as torch runs (one inside the detectors'
parallel re-fits, :mod:`demoscrub.fits`) and predicts on one: scikit-learn's forests and
neighbours grow the same model on any number, and one thread sums a forest's trees in a fixed
order.

There is no gradient: the detectors that need only fit and predict work with these models
(:func:`demoscrub.policies.fit.refit_model`), the paper's influence does not.
"""

from __future__ import annotations

import importlib
import inspect
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import torch

from demoscrub.errors import DemoscrubError, check_choice
from demoscrub.nao.keypoints import STATE_NAMES
from demoscrub.policies.nao_imitation import ACTION_NAMES, normalise_keypoints

#: ``--policy sklearn:package.module.Class``: any regressor by its import path.
CLASS_PREFIX = "sklearn:"
#: What the regressor reads: the standardised states, or the shoulder-normalised key joints.
FEATURES = ("raw", "nao-keypoints")
#: A column whose standard deviation is below this is left unscaled: the shoulders' coordinates
#: in their own frame are constant but for rounding, which scaling would blow up into noise.
MIN_SCALE = 1e-12


def feature_scale(x: np.ndarray) -> np.ndarray:
    """Per-column standard deviation (as ``knn-shapley`` scales), 1 for a column without spread."""
    spread = x.std(axis=0)
    return np.where(spread > MIN_SCALE, spread, 1.0)


def _gp_kernel():
    """A signal variance times an RBF on the standardised states, plus learned noise: without
    the noise term the GP interpolates every demonstration, misleading ones included."""
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    return ConstantKernel(1.0) * RBF(1.0) + WhiteKernel(0.1)


@dataclass(frozen=True)
class EstimatorKind:
    """A named estimator policy: its class and the defaults that differ from the class's own."""

    name: str
    class_path: str
    defaults: Callable[[], dict]
    summary: str


ESTIMATOR_POLICIES: dict[str, EstimatorKind] = {
    k.name: k
    for k in (
        EstimatorKind(
            "knn", "sklearn.neighbors.KNeighborsRegressor",
            lambda: {"n_neighbors": 5, "weights": "uniform"},
            "mean action of the 5 nearest demonstrations (the policy knn-shapley values)",
        ),
        EstimatorKind(
            "forest", "sklearn.ensemble.RandomForestRegressor",
            lambda: {"n_estimators": 100, "min_samples_leaf": 1},
            "100 bootstrapped trees grown to single demonstrations",
        ),
        EstimatorKind(
            "gbr", "sklearn.ensemble.GradientBoostingRegressor",
            lambda: {"n_estimators": 100, "learning_rate": 0.1, "max_depth": 3},
            "100 boosted trees of depth 3 per action",
        ),
        EstimatorKind(
            "gp", "sklearn.gaussian_process.GaussianProcessRegressor",
            lambda: {"kernel": _gp_kernel(), "normalize_y": True},
            "Gaussian process, RBF kernel plus noise, hyper-parameters by marginal likelihood",
        ),
    )
}


def is_estimator_policy(name: str) -> bool:
    """Whether ``name`` names an estimator policy (a named kind or ``sklearn:...``)."""
    return name in ESTIMATOR_POLICIES or name.startswith(CLASS_PREFIX)


def resolve_class(name: str) -> type:
    """The regressor class a policy name stands for; a class that cannot fit and predict, or that
    scikit-learn says is no regressor, is refused."""
    if name in ESTIMATOR_POLICIES:
        path = ESTIMATOR_POLICIES[name].class_path
    elif name.startswith(CLASS_PREFIX):
        path = name[len(CLASS_PREFIX):]
    else:
        raise DemoscrubError(
            f"unknown estimator policy {name!r}; expected one of "
            f"{', '.join(ESTIMATOR_POLICIES)} or {CLASS_PREFIX}package.module.Class"
        )
    module_name, _, class_name = path.rpartition(".")
    if not module_name or not class_name:
        raise DemoscrubError(f"--policy {name}: expected {CLASS_PREFIX}package.module.Class")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise DemoscrubError(
            f"--policy {name}: cannot import {module_name} ({exc}); is it installed?"
        ) from exc
    cls = getattr(module, class_name, None)
    if not inspect.isclass(cls):
        raise DemoscrubError(f"--policy {name}: {module_name} has no class {class_name}")
    if not (callable(getattr(cls, "fit", None)) and callable(getattr(cls, "predict", None))):
        raise DemoscrubError(f"--policy {name}: {path} is not a regressor (no fit and predict)")
    if hasattr(cls, "__sklearn_tags__"):
        from sklearn.utils import get_tags

        try:
            kind = get_tags(cls()).estimator_type
        except TypeError:  # a constructor with required arguments: judged when it is built
            kind = "regressor"
        if kind != "regressor":
            raise DemoscrubError(
                f"--policy {name}: {path} is not a regressor (scikit-learn says it is a "
                f"{kind or 'transformer or other non-regressor'})"
            )
    return cls


def _parameters(cls: type) -> list[str] | None:
    """The constructor's parameter names, or None when it takes any keyword."""
    signature = inspect.signature(cls)
    if any(p.kind is p.VAR_KEYWORD for p in signature.parameters.values()):
        return None
    return [n for n in signature.parameters if n != "self"]


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _multi_output(estimator) -> bool:
    """Whether the estimator predicts several outputs itself (scikit-learn's tags; an estimator
    without tags is trusted to, and its prediction's shape is checked)."""
    if not hasattr(estimator, "__sklearn_tags__"):
        return True
    from sklearn.utils import get_tags

    return bool(get_tags(estimator).target_tags.multi_output)


@dataclass
class EstimatorReport:
    """What fitting an estimator policy gave: its mean training loss and the time it took."""

    train_loss: float
    seconds: float
    n_train: int

    def to_dict(self) -> dict:
        return asdict(self)


class EstimatorModel:
    """A regressor as a policy model: raw states [N, d] -> raw actions [N, k].

    Parameters
    ----------
    name
        ``knn``, ``forest``, ``gbr``, ``gp`` or ``sklearn:package.module.Class``.
    params
        Constructor parameters, over the named kind's defaults; an unknown one is refused.
    seed
        ``random_state`` of an estimator that takes one and was not given it.
    features
        ``raw`` (standardised states) or ``nao-keypoints`` (shoulder-normalised key joints).
    """

    def __init__(
        self,
        name: str,
        state_dim: int,
        action_dim: int,
        params: dict | None = None,
        *,
        seed: int = 0,
        features: str = "raw",
    ) -> None:
        check_choice("features", features, FEATURES)
        if features == "nao-keypoints" and (state_dim, action_dim) != (
            len(STATE_NAMES), len(ACTION_NAMES)
        ):
            raise DemoscrubError(
                f"nao-keypoints features need {len(STATE_NAMES)} key-joint coordinates and "
                f"{len(ACTION_NAMES)} angles; got {state_dim} states and {action_dim} actions"
            )
        if params is not None and not (
            isinstance(params, dict) and all(isinstance(k, str) for k in params)
        ):
            raise DemoscrubError(f"--policy-params: expected a JSON object, got {params!r}")
        self.name, self.state_dim, self.action_dim = name, int(state_dim), int(action_dim)
        self.params, self.seed, self.features = dict(params or {}), int(seed), features
        self.cls = resolve_class(name)
        self.make_estimator()  # refuse unknown parameters before any data is read
        self.estimator_ = None
        self.state_mean_: np.ndarray | None = None
        self.state_scale_: np.ndarray | None = None

    def make_estimator(self):
        """A fresh, unfitted estimator: the kind's defaults, the given parameters, the seed."""
        known = _parameters(self.cls)
        if known is not None:
            unknown = [p for p in self.params if p not in known]
            if unknown:
                raise DemoscrubError(
                    f"--policy {self.name}: no parameter {unknown[0]!r}; its parameters are "
                    f"{', '.join(known) or 'none'}"
                )
        kind = ESTIMATOR_POLICIES.get(self.name)
        params = {**(kind.defaults() if kind else {}), **self.params}
        if (known is None or "random_state" in known) and "random_state" not in params:
            params["random_state"] = self.seed
        if known is not None and "n_jobs" in known and "n_jobs" not in params:
            params["n_jobs"] = torch.get_num_threads()
        try:
            estimator = self.cls(**params)
        except (TypeError, ValueError) as exc:
            raise DemoscrubError(f"--policy {self.name}: {_first_line(exc)}") from exc
        if self.action_dim > 1 and not _multi_output(estimator):
            from sklearn.multioutput import MultiOutputRegressor

            estimator = MultiOutputRegressor(estimator)
        return estimator

    def _features(self, states: np.ndarray) -> np.ndarray:
        states = np.asarray(states, dtype=np.float64)
        if self.features == "nao-keypoints":
            states = normalise_keypoints(torch.as_tensor(states)).numpy()
        return states

    def fit(
        self, states: np.ndarray, actions: np.ndarray, *, fit_normalisation: bool = True
    ) -> EstimatorModel:
        """Fit a fresh estimator on (states, actions); ``fit_normalisation=False`` keeps the
        standardisation of the previous fit, as the networks' re-fits keep theirs."""
        x = self._features(states)
        actions = np.asarray(actions, dtype=np.float64)
        if fit_normalisation or self.state_mean_ is None:
            self.state_mean_, self.state_scale_ = x.mean(0), feature_scale(x)
        estimator = self.make_estimator()
        # A single action is fitted as a 1-D target: scikit-learn warns on a column vector.
        target = actions[:, 0] if self.action_dim == 1 else actions
        try:
            estimator.fit((x - self.state_mean_) / self.state_scale_, target)
        except (TypeError, ValueError) as exc:
            raise DemoscrubError(f"--policy {self.name}: fit failed: {_first_line(exc)}") from exc
        if "n_jobs" not in self.params:
            _predict_serially(estimator)
        self.estimator_ = estimator
        return self

    def predict(self, states: np.ndarray) -> np.ndarray:
        """pi(s) for raw states [N, d], without the limiting filter."""
        if self.estimator_ is None:
            raise DemoscrubError(f"the {self.name} policy has not been fitted")
        x = (self._features(states) - self.state_mean_) / self.state_scale_
        predicted = np.asarray(self.estimator_.predict(x), dtype=np.float64)
        predicted = predicted.reshape(len(x), -1)
        if predicted.shape[1] != self.action_dim:
            raise DemoscrubError(
                f"--policy {self.name}: predicted {predicted.shape[1]} values per state for "
                f"{self.action_dim} actions; give it get_params so that MultiOutputRegressor can "
                "fit one per action"
            )
        return predicted

    def refitted(self, states: np.ndarray, actions: np.ndarray) -> EstimatorModel:
        """A new model of the same kind fitted on (states, actions), this one's standardisation
        kept."""
        model = EstimatorModel.__new__(EstimatorModel)
        model.__dict__.update(self.__dict__)
        model.estimator_ = None
        return model.fit(states, actions, fit_normalisation=False)

    def config(self) -> dict:
        """What rebuilds the model: name, sizes, parameters, seed and features."""
        return {
            "name": self.name,
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "params": dict(self.params),
            "seed": self.seed,
            "features": self.features,
        }


def nao_layout(state_names, action_names) -> bool:
    """Whether the columns are the Nao imitation layout (key joints in, 8 angles out, in order)."""
    return tuple(state_names) == STATE_NAMES and tuple(action_names) == ACTION_NAMES


def _predict_serially(estimator) -> None:
    """One thread for the threads :meth:`EstimatorModel.make_estimator` gave ``estimator``: a
    forest's threads add their trees' predictions in whatever order they finish, which changes
    the last bits of the sum from one run to the next."""
    names = [k for k in estimator.get_params(deep=True) if k.split("__")[-1] == "n_jobs"]
    estimator.set_params(**{k: 1 for k in names})


def fit_estimator(
    name: str,
    states: np.ndarray,
    actions: np.ndarray,
    params: dict | None = None,
    *,
    seed: int = 0,
    features: str = "raw",
) -> tuple[EstimatorModel, EstimatorReport]:
    """Fit an estimator policy and report its mean training loss (the networks' training loss:
    the squared action error averaged over actions and demonstrations)."""
    start = time.perf_counter()
    states, actions = np.asarray(states, np.float64), np.asarray(actions, np.float64)
    model = EstimatorModel(
        name, states.shape[1], actions.shape[1], params, seed=seed, features=features
    ).fit(states, actions)
    loss = float(((model.predict(states) - actions) ** 2).mean())
    return model, EstimatorReport(loss, time.perf_counter() - start, len(states))
