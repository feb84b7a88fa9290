"""Run the detection study and print its tables (docs/detectors.md shows a run).

    .venv/bin/python benchmarks/detectors.py [--small] [--policy nao-imitation] [--csv table.csv]

1. Detectors x regimes x misleading shares: AUROC, average precision, r, how many demonstrations
   Algorithm 1 removes at alpha 0.10 (and how many of them are misleading), test PCR before
   handling, after it and with the misleading demonstrations removed by hand (the oracle).
2. With --synthetic: small generated sets where the network can fit its misleading
   demonstrations (AUROC, average precision, precision among the lowest scores).
3. Per regime, why the paper's influence works or not: influence against leave-one-out
   retraining on a sample, and removing all misleading demonstrations at once against the sum of
   their influences.
"""

from __future__ import annotations

import argparse
import time

import pandas as pd

from demoscrub.atomic import atomic_path
from demoscrub.experiments.detection import (
    STUDY_DETECTORS,
    detector_table,
    influence_explanation,
    synthetic_table,
)
from demoscrub.experiments.generator import DEFAULT_REGIMES, MISLEADING_SHARES, REGIMES
from demoscrub.report.figures import detectors_figure


def markdown(frame: pd.DataFrame, digits: int = 4) -> str:
    """A markdown table of ``frame``, numbers to ``digits`` significant digits."""

    def cell(value) -> str:
        return f"{value:.{digits}g}" if isinstance(value, float) else str(value)

    lines = ["| " + " | ".join(frame.columns) + " |", "|" + "---|" * len(frame.columns)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in frame.itertuples(False)]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", action="store_true", help="720-demonstration sets")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy", default="nao-imitation")
    parser.add_argument("--regimes", nargs="+", default=list(DEFAULT_REGIMES), choices=REGIMES)
    parser.add_argument("--shares", nargs="+", type=float, default=[0.08, 0.32],
                        choices=(0.0, *MISLEADING_SHARES), help="0: the clean training set")
    parser.add_argument("--detectors", nargs="+", default=list(STUDY_DETECTORS))
    parser.add_argument("--sample-size", type=int, default=16,
                        help="leave-one-out retrainings per regime (0: skip the explanation)")
    parser.add_argument("--csv", help="also write the detector table to this CSV file")
    parser.add_argument("--figure", help="also draw the detector table into this PNG file")
    parser.add_argument("--synthetic", action="store_true",
                        help="only the small generated sets (mlp policy)")
    args = parser.parse_args()

    start = time.perf_counter()
    if args.synthetic:
        print("## Small generated sets (mlp)\n")
        print(markdown(synthetic_table(detectors=tuple(args.detectors))))
        print(f"\n{time.perf_counter() - start:.0f} s")
        return
    table = detector_table(
        tuple(args.regimes), tuple(args.shares), tuple(args.detectors), small=args.small,
        seed=args.seed, policy=args.policy, quiet=False,
    )
    print(f"## Detectors ({args.policy}, seed {args.seed}, alpha 0.10)\n")
    print(markdown(table))
    if args.csv:
        with atomic_path(args.csv) as tmp:
            table.to_csv(tmp, index=False)
    if args.figure:
        with atomic_path(args.figure) as tmp:
            detectors_figure(table).savefig(tmp, format="png", dpi=110)
    if args.sample_size:
        summaries = []
        for regime in args.regimes:
            result = influence_explanation(
                regime, 0.08, sample_size=args.sample_size, small=args.small, seed=args.seed,
                policy=args.policy, quiet=False,
            )
            print(f"\n## Leave-one-out sample, {regime}, 8 % misleading\n")
            print(markdown(result.pop("loo"), 3))
            summaries.append(result)
        print("\n## Influence against retraining\n")
        print(markdown(pd.DataFrame(summaries)))
    print(f"\n{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
