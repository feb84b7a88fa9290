"""Where `demoscrub clean` spends its time, stage by stage, and what makes the derivation faster.

    .venv/bin/python benchmarks/clean_stages.py [--threads 1] [--repeat 2] [--recipes NAME,...]
        [--scores cv-residual,auto]
        [--parts stages,command,recipes,polish,threads,refits,workers,forest]

The set: the generated key-joint benchmark (``sessions`` regime, glitches, 8 % misleading). Its
7,200 training demonstrations of seed 0, then the first 2,800 of seed 1 (350 whole episodes of 8
frames, other performers; ids, episodes and performers prefixed ``s1-``): 10,000 training
demonstrations with their own glitches. The reference set is seed 0's (2,292). Both are written
as CSV, as a user would give them.

1. Stages: the library path the command line takes (read both CSVs, check the values, derive the
   ``nao-imitation`` policy as the command does for the default detector (float32 L-BFGS, no
   polish: ``fit.derivation_for``), ``pipeline.clean`` with the default detector
   ``auto``, write the improved CSV), each stage timed by wrapping the library function that does
   it for the time of the run (nothing in the library is changed). The detector's own stages are
   the cross-validation (the trimmed re-fit and the fold fits), the rest of the candidates'
   scoring, and the proposals' re-fits.
2. The command itself, ``demoscrub clean`` in a subprocess, once, for the wall time.
3. Derivation recipes side by side in this process, interleaved ``--repeat`` times: seconds
   against the first recipe (``before``: the derivation as issue 16 found it), the objective
   reached (mean training loss, gradient norm of the regularised objective), and what the scores
   make of each theta_hat: the paper's influence and the ``--scores`` detectors' scores against
   those of the first recipe's theta_hat (Pearson and the largest difference relative to the
   largest score); for ``auto`` also the detector and alpha it chose and the rows it removed.
4. The Newton polish alone, from one L-BFGS end point, with its Hessian products in float64 or
   float32, over batches of 8192 rows or one batch.
5. L-BFGS alone at 1 and at 2 torch threads.
6. One of ``auto``'s re-fits in float64 and in float32 (what the re-fits run in now).
7. ``auto`` with its re-fits (the folds' and the proposals') one at a time and as many at once as
   :func:`demoscrub.fits.default_workers` runs by default, on the same theta_hat; the scores
   must be equal.
8. ``cv-forest`` with the forest and its trimmed re-fit grown on one thread and on ``--threads``
   (scikit-learn's ``n_jobs``, which the estimator policies take from torch's threads); the
   scores must be equal.

One machine's load changes during a run: the load average is printed beside every figure, and
only ratios measured in one run mean anything.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import functools
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from demoscrub import pipeline
from demoscrub.atomic import all_or_nothing
from demoscrub.cli.sources import load_sets
from demoscrub.data.checks import check_trainable, implausible_warning
from demoscrub.data.demoset import DemoSet
from demoscrub.data.episodic import write_decision
from demoscrub.data.io import write_demoset
from demoscrub.detectors import crossval, select
from demoscrub.detectors.paper import compute_influence
from demoscrub.detectors.registry import detect, get_detector
from demoscrub.experiments.generator import generate_benchmark
from demoscrub.fits import default_workers
from demoscrub.influence.functional import FlatPolicy
from demoscrub.policies import derivation, fit
from demoscrub.policies.derivation import as_tensor, derive_policy

POLICY = "nao-imitation"
N_TRAIN = 10_000
SHARE = 0.08


def key_joint_sets() -> tuple[DemoSet, DemoSet]:
    """(10,000 training demonstrations, the reference set): module docstring."""
    first = generate_benchmark("sessions", small=False, seed=0, errors=("glitch",))
    second = generate_benchmark("sessions", small=False, seed=1, errors=("glitch",))
    a = first.corrupted[SHARE]
    b = second.corrupted[SHARE].subset(np.arange(N_TRAIN - len(a)))

    def prefixed(values: np.ndarray) -> np.ndarray:
        return np.char.add("s1-", values.astype(str))

    extra = pd.concat(
        [a.extra, b.extra.assign(performer=prefixed(b.extra["performer"].to_numpy()))],
        ignore_index=True,
    )
    train = DemoSet(
        np.vstack([a.states, b.states]),
        np.vstack([a.actions, b.actions]),
        list(a.state_names),
        list(a.action_names),
        np.concatenate([a.ids, prefixed(b.ids)]),
        np.concatenate([a.episodes, prefixed(b.episodes)]),
        extra,
        "<nao-imitation sessions 10k>",
    )
    return train, first.reference


class StageClock:
    """Seconds spent inside library functions, wrapped for the time of a ``with`` block."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.results: dict[str, list] = defaultdict(list)
        #: within[outer][inner]: seconds of stage ``inner`` spent inside stage ``outer``.
        self.within: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self._active: list[str] = []

    @contextlib.contextmanager
    def stage(self, name: str):
        start = time.perf_counter()
        self._active.append(name)
        try:
            yield
        finally:
            self._active.pop()
            elapsed = time.perf_counter() - start
            self.seconds[name] += elapsed
            self.calls[name] += 1
            for outer in self._active:
                self.within[outer][name] += elapsed

    @contextlib.contextmanager
    def wrapping(self, targets: dict[str, tuple[object, str]]):
        """Replace ``module.attribute`` by a timed copy for each stage name, then restore."""
        originals = [(module, attribute, getattr(module, attribute))
                     for module, attribute in targets.values()]
        for name, (module, attribute) in targets.items():
            setattr(module, attribute, self._timed(name, getattr(module, attribute)))
        try:
            yield
        finally:
            for module, attribute, original in originals:
                setattr(module, attribute, original)

    def _timed(self, name: str, function):
        def timed(*args, **kwargs):
            with self.stage(name):
                result = function(*args, **kwargs)
            self.results[name].append(result)
            return result

        return timed


def load() -> str:
    return "/".join(f"{x:.1f}" for x in os.getloadavg())


def run_stages(train_csv: Path, ref_csv: Path, out_csv: Path, seed: int) -> None:
    """Part 1: the command line's library path, stage by stage."""
    clock = StageClock()
    print(f"load average before (1/5/15 min): {load()}", flush=True)
    with clock.stage("read"):
        sets = load_sets(train_csv, ref_csv)
    data, reference = sets.train, sets.reference
    with clock.stage("checks"):
        for demos in (data, reference):
            check_trainable(demos)
            implausible_warning(demos)
    with clock.stage("derive"), clock.wrapping({
        "derive/lbfgs": (derivation, "_lbfgs_in"),
        "derive/polish": (derivation, "_newton_polish"),
    }):
        policy, report = fit.fit_policy(
            data, POLICY, seed=seed, **fit.derivation_for(get_detector("auto").needs_gradient)
        )
    with clock.stage("clean"), clock.wrapping({
        "detect": (pipeline, "detect"),
        "detect/cv": (select, "held_out_losses"),
        "detect/cv/refit": (crossval, "refit_rounds"),
        "detect/cv/folds": (crossval, "fit_all"),
        "detect/candidates": (select, "candidate_scores"),
        "detect/forest": (select, "cv_forest"),
        "detect/residual": (select, "residual_scores"),
        "detect/pooled": (select, "episode_scores"),
        "detect/kinematic": (select, "misfit"),
        "detect/proposals": (select, "fit_all"),
        "algorithm1": (pipeline, "handle_scores"),
    }):
        outcome = pipeline.clean(data, reference, policy, seed=seed, group_by="default")
    with clock.stage("write"), all_or_nothing() as staging:
        write_decision(train_csv, data, outcome.kept_rows, staging, str(out_csv))

    s = clock.seconds
    refit = clock.results["detect/cv/refit"][0].history[0]
    inside = clock.within["detect/forest"]
    forest = {"refit": inside["detect/cv/refit"], "folds": inside["detect/cv/folds"]}
    d = outcome.scores.diagnostics
    rows = [
        ("read both CSVs (load_sets)", s["read"], f"{len(data):,} + {len(reference):,} rows"),
        ("value checks", s["checks"], ""),
        ("policy derivation (fit_policy)", s["derive"],
         f"{report.iterations} iterations, |grad| {report.grad_norm:.2g}, "
         f"{'converged' if report.converged else 'NOT converged'} (<= "
         f"{derivation.CONVERGED_GRAD_NORM:g}), training loss {report.train_loss:.6g}"),
        ("  L-BFGS", s["derive/lbfgs"], f"{clock.results['derive/lbfgs'][0]} iterations"),
        ("  Newton polish", s["derive/polish"],
         f"{clock.results['derive/polish'][0]} steps" if clock.results["derive/polish"]
         else "not run: auto needs no exact minimum"),
        ("  normalisation, final gradient", s["derive"] - s["derive/lbfgs"] - s["derive/polish"],
         ""),
        ("auto detector (detect)", s["detect"],
         f"chose {d.get('chosen')} at alpha {d.get('alpha')}, {d.get('n_removed_chosen')} rows; "
         f"its own total {d['seconds']['total']:.1f} s"),
        ("  policy's cross-validation", s["detect/cv"], "the two rows below"),
        ("    trimmed re-fit", s["detect/cv/refit"] - forest["refit"],
         f"{refit['refit_iterations']} L-BFGS iterations"),
        ("    fold fits", s["detect/cv/folds"] - forest["folds"],
         f"{crossval.DEFAULT_FOLDS} fits, {default_workers(crossval.DEFAULT_FOLDS)} at once"),
        ("  cv-forest", s["detect/forest"],
         f"forest fit {s['detect/forest'] - forest['refit'] - forest['folds']:.1f} s, its "
         f"trimmed re-fit {forest['refit']:.1f} s, {crossval.DEFAULT_FOLDS} fold forests "
         f"{forest['folds']:.1f} s"),
        ("  kinematic scores", s["detect/kinematic"], "policy-free"),
        ("  residual and pooled scores", s["detect/residual"] + s["detect/pooled"], ""),
        ("  candidates' rest", s["detect/candidates"] - s["detect/cv"] - s["detect/forest"]
         - s["detect/kinematic"] - s["detect/residual"] - s["detect/pooled"],
         "tolerances, minima, lags"),
        ("  proposals' re-fits", s["detect/proposals"],
         f"{d['refits']} re-fits, {default_workers(d['refits'])} at once"),
        ("  split, choice", s["detect"] - s["detect/candidates"] - s["detect/proposals"], ""),
        ("Algorithm 1 (handle_scores)", s["algorithm1"],
         f"removed {int((~outcome.kept_rows).sum())} rows"),
        ("write improved CSV", s["write"], ""),
    ]
    total = s["read"] + s["checks"] + s["derive"] + s["clean"] + s["write"]
    print("\n| stage | seconds | share | detail |\n|---|---|---|---|")
    for name, seconds, detail in rows:
        share = "" if name.startswith("  ") else f"{seconds / total:.0%}"
        print(f"| {name} | {seconds:.2f} | {share} | {detail} |")
    print(f"| total (in process) | {total:.1f} | | torch threads {torch.get_num_threads()} |")
    print(f"\nload average after: {load()}", flush=True)


def run_command(train_csv: Path, ref_csv: Path, out_csv: Path, threads: int, seed: int) -> None:
    """Part 2: ``demoscrub clean`` end to end, in its own process."""
    command = [
        sys.executable, "-m", "demoscrub", "clean", str(train_csv), str(ref_csv),
        "--out", str(out_csv), "--policy", POLICY, "--seed", str(seed), "--quiet", "--json",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    before = load()
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, env=env, check=True)
    wall = time.perf_counter() - start
    summary = json.loads(done.stdout)
    print(f"\ndemoscrub clean --policy {POLICY} (OMP_NUM_THREADS={threads}): {wall:.1f} s wall, "
          f"removed {summary['n_removed_rows']} rows, chose "
          f"{summary['diagnostics'].get('chosen')} at alpha {summary['alpha']}; load average "
          f"{before} before, {load()} after", flush=True)


@dataclass(frozen=True)
class Recipe:
    """One way to derive theta_hat: ``max_iter`` L-BFGS iterations in ``dtype`` (then
    ``float64_iter`` more in float64 when that is float32), optionally after ``warm_iter``
    iterations on ``warm_rows`` random rows, then (``polish``) the library's Newton polish with
    its Hessian products in ``polish_precision`` over batches of ``polish_batch`` rows (None:
    all rows in one). ``seed`` offsets the initial weights' seed."""

    name: str
    max_iter: int = 1000
    dtype: torch.dtype = torch.float64
    float64_iter: int = 0
    warm_rows: int = 0
    warm_iter: int = 0
    polish: bool = True
    polish_precision: torch.dtype = torch.float64
    polish_batch: int | None = None
    seed: int = 0

    @property
    def is_library(self) -> bool:
        """True when fit_policy's own derivation is this recipe."""
        return self == replace(
            Recipe(self.name), max_iter=self.max_iter, seed=self.seed
        )


#: The derivation as it was when issue 16 was filed: the polish's Hessian products over batches
#: of 8192 rows. The first recipe of a run is what the others are compared with.
BEFORE = Recipe("before", polish_batch=8192)
RECIPES = {
    r.name: r
    for r in (
        BEFORE,
        Recipe("default"),
        Recipe("float32-polish", polish_precision=torch.float32),
        Recipe("no-polish", polish=False),
        Recipe("iter-300", max_iter=300),
        Recipe("iter-3000", max_iter=3000),
        Recipe("float32-lbfgs", dtype=torch.float32),
        Recipe("float32-lbfgs+f64-100", dtype=torch.float32, float64_iter=100),
        Recipe("warm-2000-rows", warm_rows=2000, warm_iter=500, max_iter=500),
        Recipe("seed-1", seed=1),
    )
}


def recipe_derivation(recipe: Recipe):
    """A stand-in for derive_policy (same signature as fit_policy calls it) for ``recipe``."""

    def derive(module, states, actions, *, l2, loss_fn, max_iter, polish, quiet):
        start = time.perf_counter()
        s, a = as_tensor(states), as_tensor(actions)
        module.fit_normalisation(s, a)
        iterations = 0
        if recipe.warm_rows:
            rows = torch.as_tensor(
                np.random.default_rng(0).choice(len(s), recipe.warm_rows, replace=False)
            )
            iterations += derive_policy(
                module, s[rows], a[rows], l2=l2, loss_fn=loss_fn, max_iter=recipe.warm_iter,
                fit_normalisation=False, polish=False,
            ).iterations
        remaining = recipe.max_iter
        if recipe.dtype != torch.float64:
            low = copy.deepcopy(module).to(recipe.dtype)
            flat = FlatPolicy(low, loss_fn, l2)
            iterations += derivation._lbfgs(
                derivation._Objective(flat, 0.0), s.to(recipe.dtype), a.to(recipe.dtype),
                recipe.max_iter, 1e-7, True,
            )
            FlatPolicy(module).load(flat.theta().to(torch.float64))
            remaining = recipe.float64_iter
        with _polish(recipe):
            report = derive_policy(
                module, s, a, l2=l2, loss_fn=loss_fn, max_iter=remaining,
                fit_normalisation=False, polish=recipe.polish,
            )
        report.iterations += iterations
        report.seconds = time.perf_counter() - start
        return report

    return derive


@contextlib.contextmanager
def _polish(recipe: Recipe):
    """The library's polish with the recipe's precision and batches, for the time of a block."""
    library = derivation._newton_polish
    derivation._newton_polish = functools.partial(
        library, precision=recipe.polish_precision, batch_size=recipe.polish_batch
    )
    try:
        yield
    finally:
        derivation._newton_polish = library


@contextlib.contextmanager
def _threads(count: int):
    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def derive_with(recipe: Recipe, train: DemoSet, threads: int, seed: int):
    """(trained policy, report, seconds) of ``recipe`` through fit_policy."""
    library = fit.derive_policy
    if not recipe.is_library:
        fit.derive_policy = recipe_derivation(recipe)
    try:
        with _threads(threads):
            start = time.perf_counter()
            policy, report = fit.fit_policy(
                train, POLICY, seed=seed + recipe.seed, max_iter=recipe.max_iter
            )
            seconds = time.perf_counter() - start
    finally:
        fit.derive_policy = library
    return policy, report, seconds


def agreement(values: np.ndarray, baseline: np.ndarray) -> tuple[float, float]:
    """(Pearson, largest |difference| / largest |baseline|)."""
    pearson = float(np.corrcoef(values, baseline)[0, 1])
    return pearson, float(np.abs(values - baseline).max() / np.abs(baseline).max())


def run_recipes(
    train: DemoSet, reference: DemoSet, names: list[str], repeat: int, threads: int,
    seed: int, detectors: list[str],
) -> None:
    """Part 3: the recipes, interleaved, then what the scores make of each theta_hat."""
    times: dict[str, list[float]] = defaultdict(list)
    loads: dict[str, list[str]] = defaultdict(list)
    results = {}
    for round_ in range(repeat):
        for name in names:
            loads[name].append(load())
            policy, report, seconds = derive_with(RECIPES[name], train, threads, seed)
            times[name].append(seconds)
            results.setdefault(name, (policy, report))
            print(f"  round {round_ + 1} {name}: {seconds:.1f} s, {report.iterations} iterations,"
                  f" |grad| {report.grad_norm:.2g}, load {loads[name][-1]}", flush=True)
    base = float(np.median(times[names[0]]))
    print(f"\n| recipe | seconds (each round) | ratio to {names[0]} | iterations | training loss |"
          " objective | gradient norm | converged |\n|---|---|---|---|---|---|---|---|")
    for name in names:
        policy, report = results[name]
        flat = FlatPolicy(policy.module, l2=report.l2)
        theta = flat.theta()
        s, a = as_tensor(train.states), as_tensor(train.actions)
        with torch.no_grad():
            objective = float(flat.objective(theta, s, a))
        each = ", ".join(f"{t:.1f}" for t in times[name])
        print(f"| {name} | {each} | {np.median(times[name]) / base:.2f} | {report.iterations} |"
              f" {report.train_loss:.6g} | {objective:.6g} | {report.grad_norm:.2g} |"
              f" {report.converged} |", flush=True)
    if not detectors:
        return
    print(f"\nscores of each theta_hat against {names[0]}'s: Pearson / largest difference "
          "relative to the largest score; for auto its choice and the rows it removes",
          flush=True)
    header = ["recipe", "paper influence", *detectors]
    if "auto" in detectors:
        header += ["auto's choice", f"rows removed (also by {names[0]})"]
    print("\n| " + " | ".join([*header, "seconds"]) + " |\n" + "|---" * (len(header) + 1) + "|")
    baseline: dict[str, np.ndarray] = {}
    for name in names:
        policy, _ = results[name]
        seconds = []
        with _threads(threads):
            start = time.perf_counter()
            values = {"paper influence": compute_influence(policy, train, reference).influence}
            seconds.append(time.perf_counter() - start)
            chosen = {}
            for detector in detectors:
                start = time.perf_counter()
                options = {"group_by": None} if detector == "auto" else {}
                scores = detect(detector, policy, train, reference, seed=seed, **options)
                seconds.append(time.perf_counter() - start)
                values[detector] = scores.score
                chosen[detector] = scores.diagnostics
        if "auto" in detectors:
            d = chosen["auto"]
            values["auto removed"] = ~pipeline.handle_scores(
                train, values["auto"], alpha=d["alpha"]
            )[1]
        baseline = baseline or values
        cells = [name]
        for column in ("paper influence", *detectors):
            pearson, largest = agreement(values[column], baseline[column])
            cells.append(f"{pearson:.6f} / {largest:.2g}")
        if "auto" in detectors:
            removed, before = values["auto removed"], baseline["auto removed"]
            cells += [f"{d['chosen']} at {d['alpha']}",
                      f"{int(removed.sum())} ({int((removed & before).sum())})"]
        cells.append(", ".join(f"{x:.1f}" for x in seconds))
        print("| " + " | ".join(cells) + " |", flush=True)


#: (name, precision, rows per batch, CG iterations per step) of the polish's Hessian products.
POLISHES = (
    ("float64, batches of 8192 rows (before)", torch.float64, 8192, 50),
    ("float64, one batch (default)", torch.float64, None, 50),
    ("float32, one batch", torch.float32, None, 50),
    ("float32, one batch, 100 CG iterations", torch.float32, None, 100),
)


def run_polish(train: DemoSet, repeat: int, threads: int, seed: int) -> None:
    """Part 4: the Newton polish alone, from one L-BFGS end point, in each precision and
    batching of its Hessian products, interleaved."""
    with _threads(threads):
        policy, _ = fit.fit_policy(train, POLICY, seed=seed, polish=False)
    s, a = as_tensor(train.states), as_tensor(train.actions)
    l2 = fit.policy_l2(policy)
    times: dict[str, list[float]] = defaultdict(list)
    reached = {}
    print(f"\nthe polish alone from the end of {POLICY}'s 1000 L-BFGS iterations, {repeat} "
          "interleaved round(s):", flush=True)
    for _ in range(repeat):
        for name, precision, batch, cg_iter in POLISHES:
            module = copy.deepcopy(policy.module)
            objective = derivation._Objective(FlatPolicy(module, l2=l2), 0.0)
            before = load()
            with _threads(threads):
                start = time.perf_counter()
                steps = derivation._newton_polish(
                    objective, s, a, 1e-7, True, cg_iter=cg_iter, precision=precision,
                    batch_size=batch,
                )
                times[name].append(time.perf_counter() - start)
            value, grad = objective.value_and_grad(objective.flat.theta(), s, a)
            reached[name] = steps, float(value), float(grad.norm())
            print(f"  {name}: {times[name][-1]:.1f} s, load {before}", flush=True)
    base = np.median(times[POLISHES[0][0]])
    print("\n| polish products | seconds (each round) | ratio | steps | objective | gradient norm |"
          "\n|---|---|---|---|---|---|")
    for name, *_ in POLISHES:
        steps, value, grad = reached[name]
        each = ", ".join(f"{x:.1f}" for x in times[name])
        print(f"| {name} | {each} | {np.median(times[name]) / base:.2f} | {steps} |"
              f" {value:.9g} | {grad:.3g} |", flush=True)


def run_threads(train: DemoSet, repeat: int, iterations: int, seed: int) -> None:
    """Part 5: L-BFGS alone (``iterations``, no polish) at 1 and at 2 torch threads, interleaved."""
    times: dict[int, list[float]] = defaultdict(list)
    print(f"\n{iterations} L-BFGS iterations (no polish), 1 and 2 threads, {repeat} interleaved "
          "round(s):", flush=True)
    for _ in range(repeat):
        for count in (1, 2):
            before = load()
            with _threads(count):
                start = time.perf_counter()
                fit.fit_policy(train, POLICY, seed=seed, max_iter=iterations, polish=False)
                times[count].append(time.perf_counter() - start)
            print(f"  {count} thread(s): {times[count][-1]:.1f} s, load {before}", flush=True)
    ratio = np.median(times[2]) / np.median(times[1])
    print(f"2 threads take {ratio:.2f}x the time of 1 (medians "
          f"{np.median(times[2]):.1f} s, {np.median(times[1]):.1f} s)", flush=True)


def run_refits(train: DemoSet, repeat: int, seed: int) -> None:
    """Part 6: one of auto's re-fits (refit_max_iter L-BFGS iterations, warm-started, without a
    random 5 % of the rows) in float64 and in float32, interleaved."""
    policy, _ = fit.fit_policy(train, POLICY, seed=seed, **fit.derivation_for(False))
    keep = np.random.default_rng(seed).random(len(train)) > 0.05
    l2 = fit.policy_l2(policy)
    times: dict[str, list[float]] = defaultdict(list)
    losses = {}
    print(f"\none re-fit of {crossval.FOLD_MAX_ITER} L-BFGS iterations on {int(keep.sum()):,} "
          f"rows, float64 and float32, {repeat} interleaved round(s):", flush=True)
    for _ in range(repeat):
        for precision in (torch.float64, torch.float32):
            module = copy.deepcopy(policy.module)
            before = load()
            start = time.perf_counter()
            report = derive_policy(
                module, train.states[keep], train.actions[keep], l2=l2,
                max_iter=crossval.FOLD_MAX_ITER, fit_normalisation=False, polish=False,
                precision=precision,
            )
            times[str(precision)].append(time.perf_counter() - start)
            losses[str(precision)] = report.train_loss
            print(f"  {precision}: {times[str(precision)][-1]:.2f} s, training loss "
                  f"{report.train_loss:.6g}, load {before}", flush=True)
    f64, f32 = (np.median(times[str(p)]) for p in (torch.float64, torch.float32))
    print(f"float32 takes {f32 / f64:.2f}x the time of float64 (medians {f32:.2f} s, "
          f"{f64:.2f} s); training loss {losses[str(torch.float32)]:.6g} against "
          f"{losses[str(torch.float64)]:.6g}", flush=True)


def run_workers(train: DemoSet, reference: DemoSet, seed: int) -> None:
    """Part 7: the default detector with its re-fits one at a time and with the default number
    at once (:func:`demoscrub.fits.default_workers`), side by side on the same theta_hat; the
    scores must be equal."""
    policy, _ = fit.fit_policy(train, POLICY, seed=seed, **fit.derivation_for(False))
    many = default_workers(64)
    times, scores = {}, {}
    print(f"\nauto with its re-fits 1 and {many} at once:", flush=True)
    for workers in (1, many):
        before = load()
        start = time.perf_counter()
        result = detect("auto", policy, train, reference, seed=seed, workers=workers)
        times[workers] = time.perf_counter() - start
        scores[workers] = result.score
        print(f"  {workers} at once: {times[workers]:.1f} s ({result.diagnostics['refits']} "
              f"proposals' re-fits, chose {result.diagnostics['chosen']}), load {before}",
              flush=True)
    assert np.array_equal(scores[1], scores[many]), "the scores depend on the workers"
    print(f"{many} at once take {times[many] / times[1]:.2f}x the time of 1 at once; the scores "
          "are equal", flush=True)


def run_forest(train: DemoSet, reference: DemoSet, repeat: int, threads: int, seed: int) -> None:
    """Part 8: ``cv-forest`` with its serial forest fits (the forest, its trimmed re-fit) on one
    thread and on ``threads``, interleaved; the fold forests run side by side either way, and
    the scores must be equal."""
    policy, _ = fit.fit_policy(train, POLICY, seed=seed, **fit.derivation_for(False))
    counts = (1, threads)
    times: dict[int, list[float]] = defaultdict(list)
    scores = {}
    print(f"\ncv-forest with its serial forest fits on {' and '.join(map(str, counts))} "
          f"thread(s), {repeat} interleaved round(s):", flush=True)
    for _ in range(repeat):
        for count in counts:
            before = load()
            with _threads(count):
                start = time.perf_counter()
                result = detect("cv-forest", policy, train, reference, seed=seed)
                times[count].append(time.perf_counter() - start)
            scores[count] = result.score
            print(f"  {count} thread(s): {times[count][-1]:.1f} s, load {before}", flush=True)
    assert np.array_equal(scores[1], scores[threads]), "cv-forest depends on the threads"
    one, many = (np.median(times[c]) for c in counts)
    print(f"{threads} threads take {many / one:.2f}x the time of 1 (medians {many:.1f} s, "
          f"{one:.1f} s); the scores are equal", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=torch.get_num_threads(),
                        help="torch threads of the stages and the command (default: torch's "
                        "own choice, what the command gets unless OMP_NUM_THREADS is set)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--recipes", default=",".join(RECIPES),
                        help="comma-separated, the first the others are compared with; of "
                        f"{', '.join(RECIPES)}")
    parser.add_argument("--parts",
                        default="stages,command,recipes,polish,threads,refits,workers,forest",
                        help="which of stages, command, recipes, polish, threads, refits, "
                        "workers, forest to run")
    parser.add_argument("--thread-iterations", type=int, default=200,
                        help="threads: L-BFGS iterations of each timing")
    parser.add_argument("--scores", default="cv-residual",
                        help="recipes: detectors whose scores each theta_hat is judged by, "
                        "beside the paper's influence (comma-separated, e.g. cv-residual,auto; "
                        "'none': time only)")
    args = parser.parse_args()
    names = args.recipes.split(",")
    unknown = [n for n in names if n not in RECIPES]
    if unknown:
        parser.error(f"--recipes: unknown {unknown[0]!r}; expected some of {', '.join(RECIPES)}")
    parts = args.parts.split(",")
    torch.set_num_threads(args.threads)
    print(f"{os.cpu_count()} CPUs, torch {torch.__version__}, {args.threads} thread(s); "
          f"load average {load()}", flush=True)
    train, reference = key_joint_sets()
    print(f"training set: {len(train):,} demonstrations ({len(np.unique(train.episodes))} "
          f"episodes), reference set: {len(reference):,}", flush=True)
    with tempfile.TemporaryDirectory() as folder:
        train_csv, ref_csv = Path(folder, "train.csv"), Path(folder, "ref.csv")
        write_demoset(train, train_csv)
        write_demoset(reference, ref_csv)
        if "stages" in parts:
            run_stages(train_csv, ref_csv, Path(folder, "improved.csv"), args.seed)
        if "command" in parts:
            run_command(train_csv, ref_csv, Path(folder, "cli.csv"), args.threads, args.seed)
        if "recipes" in parts:
            sets = load_sets(train_csv, ref_csv)
            print(f"\nderivation recipes, {args.repeat} interleaved round(s):", flush=True)
            detectors = [] if args.scores == "none" else args.scores.split(",")
            run_recipes(sets.train, sets.reference, names, args.repeat, args.threads,
                        args.seed, detectors)
        if "polish" in parts:
            run_polish(load_sets(train_csv, ref_csv).train, args.repeat + 1, args.threads,
                       args.seed)
        if "threads" in parts:
            run_threads(load_sets(train_csv, ref_csv).train, args.repeat + 1,
                        args.thread_iterations, args.seed)
        if "refits" in parts:
            run_refits(load_sets(train_csv, ref_csv).train, args.repeat, args.seed)
        if "workers" in parts:
            sets = load_sets(train_csv, ref_csv)
            run_workers(sets.train, sets.reference, args.seed)
        if "forest" in parts:
            sets = load_sets(train_csv, ref_csv)
            run_forest(sets.train, sets.reference, args.repeat, args.threads, args.seed)


if __name__ == "__main__":
    main()
