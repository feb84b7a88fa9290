"""`demoscrub clean` at two git revisions, alternated in one run: the ratio a change made.

    .venv/bin/python benchmarks/clean_revisions.py BEFORE [AFTER] [--rounds 2] [--threads 2]

The set is ``clean_stages.py``'s: 10,000 generated key-joint training demonstrations and the
2,292 of the reference set, written as CSV. Each revision is checked out into a temporary git
worktree (AFTER defaults to the working tree itself, uncommitted changes included) and its
``src`` put first on the path of this virtualenv's Python, so both run with the same libraries.
The commands alternate, ``--rounds`` times each, so that a change in the machine's load falls on
both; the load average is printed beside every run. Printed: each run's wall seconds, rows
removed and the detector chosen, then the best of each revision and their ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from clean_stages import POLICY, key_joint_sets

from demoscrub.data.io import write_demoset

ROOT = Path(__file__).resolve().parent.parent


def run_clean(src: Path, train: Path, ref: Path, out: Path, threads: int) -> tuple[float, dict]:
    out.unlink(missing_ok=True)
    env = {**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": str(threads)}
    command = [sys.executable, "-m", "demoscrub", "clean", str(train), str(ref), "--out",
               str(out), "--policy", POLICY, "--quiet", "--json"]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, env=env, check=True)
    return time.perf_counter() - start, json.loads(done.stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before")
    parser.add_argument("after", nargs="?", default=None,
                        help="a revision (default: the working tree)")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        trees = {}
        for label, revision in (("before", args.before), ("after", args.after)):
            if revision is None:
                trees[f"{label} (working tree)"] = ROOT
                continue
            tree = tmp / label
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q",
                            str(tree), revision], check=True)
            trees[f"{label} ({revision})"] = tree
        try:
            train, reference = key_joint_sets()
            write_demoset(train, tmp / "train.csv")
            write_demoset(reference, tmp / "ref.csv")
            best: dict[str, float] = {}
            for round_ in range(1, args.rounds + 1):
                for label, tree in trees.items():
                    seconds, summary = run_clean(tree / "src", tmp / "train.csv",
                                                 tmp / "ref.csv", tmp / "out.csv", args.threads)
                    best[label] = min(best.get(label, seconds), seconds)
                    print(f"round {round_}, {label}: {seconds:.1f} s wall, removed "
                          f"{summary['n_removed_rows']} rows, chose "
                          f"{summary['diagnostics'].get('chosen')} at alpha {summary['alpha']}; "
                          f"load {os.getloadavg()[0]:.1f}", flush=True)
            (first, a), (second, b) = best.items()
            print(f"\nbest of {args.rounds}: {first} {a:.1f} s, {second} {b:.1f} s, "
                  f"ratio {b / a:.2f}x")
        finally:
            for tree in trees.values():
                if tree != ROOT:
                    subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                    str(tree)], check=False)


if __name__ == "__main__":
    main()
