"""Policies with and without gradients on the generated benchmark: per regime, error kind and
misleading share, the `nao-imitation` ConvNet with the paper's influence and with `auto`, `knn`
with `knn-shapley`, and `forest` with `cv-residual` and `auto`. For each: AUROC of the score for
the misleading demonstrations, precision of the removal (Algorithm 1 at the alpha `auto` chose,
0.10 otherwise), the share of the PCR gap recovered (the policy re-derived, of the same kind, on
what is kept, against its own oracle derived without exactly the misleading demonstrations) and
the detector's seconds.

Every cell is one call of the error-kind study's own row function
(`demoscrub.experiments.error_kinds.study_rows`: the same detection, handling, metrics and
`metrics.gap_recovered`), with that policy and those detectors; every random choice is seeded
by `--seed` (the generated sets, the derivations, the detectors).

    .venv/bin/python benchmarks/policies.py [--regimes sessions] [--kinds glitch lag]
        [--shares 0.08 0.32] [--mixed] [--policies knn forest] [--csv out.csv]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import pandas as pd
import torch
from error_kinds import cell  # the error-kind study's own cell format, beside this script

from demoscrub.atomic import atomic_path
from demoscrub.experiments.error_kinds import study_rows
from demoscrub.experiments.generator import DEFAULT_REGIMES, ERROR_KINDS, REGIMES, check_errors

#: Each policy with the detectors it is compared with.
COMPARED: dict[str, tuple[str, ...]] = {
    "nao-imitation": ("paper", "auto"),
    "knn": ("knn-shapley",),
    "forest": ("cv-residual", "auto"),
}
COLUMNS = [
    "regime",
    "errors",
    "share",
    "policy",
    "detector",
    "auroc",
    "n_misleading",
    "n_removed",
    "precision",
    "pcr_before",
    "pcr_after",
    "pcr_oracle",
    "gap_recovered",
    "seconds",
]
#: Also in the CSV file: what alpha Algorithm 1 used, whether `auto` chose, the two derivations'
#: seconds and the load average when the row was done.
EXTRA = ["alpha", "auto", "recall", "derive_seconds", "load"]


def load() -> str:
    """The 1-minute load average, to print beside every time."""
    return f"{os.getloadavg()[0]:.2f}"


class CellLines:
    """Stands in for the study's progress bar: a line on stderr per finished cell (share x
    detector, in the order :func:`study_rows` runs them)."""

    def __init__(self, labels: list[str], done: int, total: int):
        self.labels, self.done, self.total = iter(labels), done, total
        self.last = time.perf_counter()

    def advance(self) -> None:
        self.done += 1
        now = time.perf_counter()
        print(
            f"[{self.done}/{self.total}] {next(self.labels)}: {now - self.last:.0f} s "
            f"(load {load()})",
            file=sys.stderr,
            flush=True,
        )
        self.last = now


def jobs(regimes, kinds, mixed: bool) -> list[tuple[str, tuple[str, ...]]]:
    """(regime, error kinds) pairs: each kind the regime admits alone, and with ``mixed`` all
    of ERROR_KINDS the regime admits together (the study's ``all``)."""
    out = []
    for regime in regimes:
        admitted = [k for k in kinds if not (regime == "iid" and k == "lag")]
        out += [(regime, check_errors((k,), regime)) for k in admitted]
        if mixed:
            every = [k for k in ERROR_KINDS if not (regime == "iid" and k == "lag")]
            out.append((regime, check_errors(tuple(every), regime)))
    return out


def markdown_row(row: dict) -> str:
    return "| " + " | ".join(cell(row.get(column)) for column in COLUMNS) + " |"


def policy_table(
    regimes, kinds, shares, policies, *, mixed: bool, seed: int, csv: str | None = None
) -> pd.DataFrame:
    """The comparison's rows. Each (regime, kinds, policy) block is printed on stdout and
    appended to ``csv`` as soon as it is done, so an interrupted run keeps what it finished."""
    work = jobs(regimes, kinds, mixed)
    total = len(work) * len(shares) * sum(len(COMPARED[p]) for p in policies)
    rows, done = [], 0
    for regime, errors in work:
        for policy in policies:
            detectors = COMPARED[policy]
            name = "+".join(errors) if len(errors) == 1 else "all"
            labels = [
                f"{regime} {name} {share:g} {policy} {detector}"
                for share in shares
                for detector in detectors
            ]
            bar = CellLines(labels, done, total)
            cells = study_rows(
                regime,
                errors,
                shares,
                detectors,
                small=True,
                seed=seed,
                policy=policy,
                bar=bar,
            )
            done = bar.done
            for row in cells:
                row["errors"] = name
                if row["auto"]:
                    row["detector"] = f"auto: {row['detector']}"
                row["load"] = os.getloadavg()[0]
                print(markdown_row(row), flush=True)
            if csv:  # the shared columns as it goes; every column at the end
                partial = pd.DataFrame(cells).reindex(columns=[*COLUMNS, *EXTRA])
                partial.to_csv(csv, mode="a", header=not rows, index=False)
            rows += cells
    return pd.DataFrame(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--regimes", nargs="+", default=list(DEFAULT_REGIMES), choices=REGIMES
    )
    parser.add_argument("--kinds", nargs="+", default=list(ERROR_KINDS), choices=ERROR_KINDS)
    parser.add_argument("--shares", nargs="+", type=float, default=[0.08, 0.32])
    parser.add_argument(
        "--mixed", action="store_true", help="also all of the regime's kinds together"
    )
    parser.add_argument("--policies", nargs="+", default=list(COMPARED), choices=list(COMPARED))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads (1: no oversubscription on 2 cores)"
    )
    parser.add_argument("--csv", help="also write the rows to this CSV file, block by block")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    start, load_start = time.perf_counter(), load()
    if args.csv:
        Path(args.csv).unlink(missing_ok=True)
    print("| " + " | ".join(COLUMNS) + " |\n|" + "---|" * len(COLUMNS), flush=True)
    table = policy_table(
        args.regimes,
        args.kinds,
        args.shares,
        args.policies,
        mixed=args.mixed,
        seed=args.seed,
        csv=args.csv,
    )
    if args.csv:
        with atomic_path(args.csv) as tmp:
            table.to_csv(tmp, index=False)
    print(
        "\n"
        f"small sets (720 training, 240 reference, 240 test), seed {args.seed}, "
        f"{time.perf_counter() - start:.0f} s, load average {load_start} at the start and "
        f"{load()} at the end (`auto` rows name the candidate it chose; `seconds`: the "
        "detector's own time)"
    )
    print("| " + " | ".join(COLUMNS) + " |\n|" + "---|" * len(COLUMNS))
    for row in table[COLUMNS].itertuples(False):
        print("| " + " | ".join(cell(v) for v in row) + " |")


if __name__ == "__main__":
    main()
