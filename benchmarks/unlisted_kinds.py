"""Recording faults the benchmark does not generate: a check of what nothing was tuned on.

    .venv/bin/python benchmarks/unlisted_kinds.py [--regimes sessions mocap] [--share 0.08]
        [--kinds dropout gain frozen] [--detectors auto cv-residual kinematic] [--seed 0]

``demoscrub benchmark nao-imitation --errors ...`` has eight kinds of error, and the defaults were
judged on them. This script corrupts the benchmark's clean small training set (720
demonstrations) with three faults it never makes, so the figures say how the detectors do on
errors they were not chosen for:

- ``dropout``: the pose estimator misses a joint and reports it at (0, 0), as OpenPose writes an
  undetected joint (an elbow or a wrist, in ``--share`` of the rows); the action is right;
- ``gain``: whole episodes recorded through a device with a gain error, every angle 1.6 times as
  far from the set's mean pose;
- ``frozen``: the teleoperation stream stalls, and 1-3 frames after a frame repeat its action
  (rows that moved by more than 0.05 rad count as misleading).

Per regime, kind and detector: AUROC, rows removed (by Algorithm 1 at the detector's alpha: the
chosen one for ``auto``, 0.10 otherwise), precision and recall of removal, and test PCR before,
after and for the oracle (the policy re-derived without exactly the misleading rows).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from demoscrub.data.demoset import DemoSet
from demoscrub.detectors.registry import detect
from demoscrub.experiments.generator import generate_benchmark
from demoscrub.handling import algorithm1
from demoscrub.metrics import detection_quality, pcr
from demoscrub.pipeline import fit_policy

POLICY = "nao-imitation"
GAIN = 1.6
FROZEN_FRAMES = 3
LEAST_MOVE = 0.05


def dropout(clean: DemoSet, share: float, rng) -> tuple[DemoSet, np.ndarray]:
    states = clean.states.copy()
    bad = rng.random(len(clean)) < share
    for row in np.flatnonzero(bad):
        joint = rng.integers(2, 6)  # LElbow, RElbow, LWrist, RWrist
        states[row, 2 * joint:2 * joint + 2] = 0.0
    return replace(clean, states=states, source="<dropout>"), bad


def gain(clean: DemoSet, share: float, rng) -> tuple[DemoSet, np.ndarray]:
    episodes = np.unique(clean.episodes)
    chosen = rng.choice(episodes, int(round(share * len(episodes))), replace=False)
    bad = np.isin(clean.episodes, chosen)
    actions = clean.actions.copy()
    mean = actions.mean(0)
    actions[bad] = mean + GAIN * (actions[bad] - mean)
    return replace(clean, actions=actions, source="<gain>"), bad


def frozen(clean: DemoSet, share: float, rng) -> tuple[DemoSet, np.ndarray]:
    actions = clean.actions.copy()
    episodes = clean.episodes
    for start in np.flatnonzero(rng.random(len(clean)) < share / FROZEN_FRAMES):
        run = [start + k for k in range(1, FROZEN_FRAMES + 1)
               if start + k < len(clean) and episodes[start + k] == episodes[start]]
        actions[run] = actions[start]
    bad = np.linalg.norm(actions - clean.actions, axis=1) > LEAST_MOVE
    return replace(clean, actions=actions, source="<frozen>"), bad


KINDS = {"dropout": dropout, "gain": gain, "frozen": frozen}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--regimes", nargs="+", default=["sessions", "mocap"])
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=list(KINDS))
    parser.add_argument("--share", type=float, default=0.08)
    parser.add_argument("--detectors", nargs="+", default=["auto", "cv-residual", "kinematic"])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print("| regime | kind | misleading | detector (chosen, alpha) | AUROC | removed | precision, "
          "recall | PCR before / after / oracle | seconds |")
    print("|---|---|---|---|---|---|---|---|---|")
    for regime in args.regimes:
        bench = generate_benchmark(regime, small=True, seed=args.seed)
        for kind in args.kinds:
            rng = np.random.default_rng([args.seed, list(KINDS).index(kind)])
            train, bad = KINDS[kind](bench.clean, args.share, rng)
            base, _ = fit_policy(train, POLICY, seed=args.seed)
            oracle, _ = fit_policy(train.subset(~bad), POLICY, seed=args.seed)
            before = pcr(base.predict(bench.test.states), bench.test.actions)
            best = pcr(oracle.predict(bench.test.states), bench.test.actions)
            for name in args.detectors:
                start = time.perf_counter()
                scores = detect(name, base, train, bench.reference, seed=args.seed, quiet=True)
                alpha = scores.diagnostics.get("alpha", 0.10)
                handling = algorithm1(scores.score, alpha)
                after = before
                if len(handling.removed):
                    kept, _ = fit_policy(train.subset(handling.kept), POLICY, seed=args.seed)
                    after = pcr(kept.predict(bench.test.states), bench.test.actions)
                quality = detection_quality(-scores.score, bad, handling.removed)
                precision = "–" if quality.precision is None else f"{quality.precision:.2f}"
                chosen = scores.diagnostics.get("chosen", name)
                label = name if name != "auto" else f"auto ({chosen}, {alpha})"
                print(f"| {regime} | {kind} | {int(bad.sum())} | {label} | {quality.auroc:.3f} | "
                      f"{quality.n_removed} | {precision}, {quality.recall:.2f} | "
                      f"{before:.1f} / {after:.1f} / {best:.1f} | "
                      f"{time.perf_counter() - start:.0f} |", flush=True)


if __name__ == "__main__":
    main()
