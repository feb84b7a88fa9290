"""The error-kind study (demoscrub.experiments.error_kinds): per regime, kind of recording error
(each alone and all mixed) and misleading share, each detector's AUROC (also within equal episode
lengths), average precision, removal precision and recall, test PCR before / after / oracle and the
share of the PCR gap recovered; with mixtures, the recall of every kind.

    .venv/bin/python benchmarks/error_kinds.py [--full] [--kinds glitch mirror] [--csv out.csv]
"""

from __future__ import annotations

import argparse
import time

from demoscrub.atomic import atomic_path
from demoscrub.experiments.error_kinds import STUDY_DETECTORS, error_kind_table
from demoscrub.experiments.generator import DEFAULT_REGIMES, ERROR_KINDS, MISLEADING_SHARES, REGIMES

COLUMNS = [
    "regime",
    "errors",
    "share",
    "detector",
    "alpha",
    "auroc",
    "auroc_length_controlled",
    "n_misleading",
    "n_removed",
    "precision",
    "recall",
    "pcr_before",
    "pcr_after",
    "pcr_oracle",
    "gap_recovered",
    "seconds",
]


def cell(value) -> str:
    if value is None or value != value:
        return "–"
    return f"{value:.3g}" if isinstance(value, float) else str(value)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--full", action="store_true", help="the paper's sizes (7200 training)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy", default="nao-imitation")
    parser.add_argument("--regimes", nargs="+", default=list(DEFAULT_REGIMES), choices=REGIMES)
    parser.add_argument("--kinds", nargs="+", default=list(ERROR_KINDS), choices=ERROR_KINDS)
    parser.add_argument(
        "--shares", nargs="+", type=float, default=[0.08, 0.32], choices=MISLEADING_SHARES
    )
    parser.add_argument("--detectors", nargs="+", default=list(STUDY_DETECTORS))
    parser.add_argument("--no-mixed", action="store_true", help="skip the mixture of all kinds")
    parser.add_argument("--csv", help="also write the table to this CSV file")
    parser.add_argument("--views", type=int, default=1, help="camera views of each moment")
    parser.add_argument("--per-view", action="store_true",
                        help="one-image errors on single views, the shares counting rows")
    parser.add_argument("--mixed-only", action="store_true", help="only the mixture of --kinds")
    args = parser.parse_args()
    start = time.perf_counter()
    table = error_kind_table(
        args.regimes,
        args.kinds,
        args.shares,
        args.detectors,
        mixed=not args.no_mixed,
        small=not args.full,
        seed=args.seed,
        policy=args.policy,
        quiet=False,
        views=args.views,
        alone=not args.mixed_only,
        per_view=args.per_view,
    )
    if args.csv:
        with atomic_path(args.csv) as tmp:
            table.to_csv(tmp, index=False)
    print(
        f"{'full' if args.full else 'small'} sets, {args.views} view(s), policy {args.policy}, "
        f"seed {args.seed}, "
        f"{time.perf_counter() - start:.0f} s"
    )
    print("| " + " | ".join(COLUMNS) + " |\n|" + "---|" * len(COLUMNS))
    for row in table[COLUMNS].itertuples(False):
        print("| " + " | ".join(cell(v) for v in row) + " |")
    recalls = [c for c in table.columns if c.startswith("recall_")]
    mixed = table.dropna(subset=recalls, how="all") if recalls else table.iloc[:0]
    if len(mixed):
        print("\nrecall per kind in the mixtures")
        print(mixed[["regime", "share", "detector", *recalls]].to_string(index=False))


if __name__ == "__main__":
    main()
