"""`auto` choosing once against choosing again on what it keeps (``AutoOptions.rounds``), judged
by the policy re-derived on what each keeps: per generated set (regime, error kinds, misleading
share; clean sets at several seeds), the rows removed, the precision and recall of the removal,
the test PCR before / after / oracle and the share of the PCR gap recovered, and what each round
chose. Both run on the same sets, one after the other; test data is only read to judge.

    .venv/bin/python benchmarks/rounds.py [--regimes sessions] [--kinds glitch mirror] [--csv f]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
import pandas as pd
from error_kinds import cell  # the sibling script (benchmarks/ is on the path when run)

from demoscrub.atomic import atomic_path
from demoscrub.detectors.select import AutoOptions, auto, split_reference
from demoscrub.experiments.generator import ERROR_KINDS, generate_benchmark
from demoscrub.handling import algorithm1
from demoscrub.metrics import gap_recovered, pcr
from demoscrub.policies.fit import derivation_for, fit_policy

LEAST_GAP = 2.0


def judged(train, misleading, bench, policy_name, seed, options, before, oracle, base) -> dict:
    """One `auto` run with ``options`` on ``train``, judged by the policy re-derived on what it
    keeps."""
    start = time.perf_counter()
    scores = auto(base, train, bench.reference, options, seed=seed)
    seconds = time.perf_counter() - start
    d = scores.diagnostics
    removed = np.zeros(len(train), dtype=bool)
    removed[algorithm1(scores.score, d["alpha"]).removed] = True
    after = before
    if removed.any():
        kept, _ = fit_policy(train.subset(~removed), policy_name, seed=seed)
        after = pcr(kept.predict(bench.test.states), bench.test.actions)
    hits = int((removed & misleading).sum())
    return {
        "rounds_chosen": " / ".join(f"{r['chosen']} {r['n_removed']}" for r in d["choice_rounds"]),
        "n_removed": int(removed.sum()),
        "precision": hits / removed.sum() if removed.any() else None,
        "recall": hits / misleading.sum() if misleading.any() else None,
        "pcr_after": after,
        "gap_recovered": gap_recovered(before, after, oracle, LEAST_GAP)
        if misleading.any() else None,
        "refits": d["refits"],
        "seconds": seconds,
    }


def study_set(regime, errors, share, seed, policy_name, most_rounds, small=True,
              as_clean=False, stop=False, alphas=None, lag_rules=False,
              kinematic_rules=False, without_sides=False, sides_only=False,
              criteria=False, put_back=None, base_options=None, gain_bounds=None,
              views=1, per_view=False, placebos=None, view_misfits=None,
              acquit=None) -> list[dict]:
    """Both runs on one set; ``as_clean``: theta_hat derived as `clean` derives it for `auto`
    (float32, no polish), else with `fit_policy`'s default; ``stop``: instead of once against
    rounds, `auto` (``most_rounds``) with theta_hat as `clean` derives it against theta_hat
    stopped early on the anchor half of the reference set (the one `auto` splits off);
    ``alphas``: instead of once against rounds, `auto` (``most_rounds``) with its own alphas
    against these; ``lag_rules``: `auto` (``most_rounds``) with `temporal`'s normal null
    against its teacher-calibrated zero point; ``kinematic_rules``: `auto` (``most_rounds``) with
    the kinematic chi-square rule against its tolerance widened to the teacher's tail;
    ``without_sides``: `auto` (``most_rounds``) with its default candidates against them and
    ``sides``, ``sides+cv`` (``sides_only``: the latter alone); ``criteria``: `auto`
    (``most_rounds``) judging the re-fits by the squared validation criterion against the log
    one, and the log one with ``sides``, ``sides+cv`` among the candidates; ``put_back`` (a
    list of quantiles): `auto` with ``base_options`` putting back at each; ``gain_bounds`` (a
    list, None for the one-standard-error rule alone): `auto` with ``base_options`` and each
    first-round gain bound; ``placebos`` (a list of counts): `auto` with ``base_options`` and
    each count of the first round's placebo re-fits; ``view_misfits`` (a list of
    ``AutoOptions.view_misfits`` rules) and ``acquit`` (``"off"``, ``"on"``): `auto` with
    ``base_options`` and each. Every moment
    is seen by ``views`` cameras (``per_view``: one-image errors on single views,
    :func:`~demoscrub.experiments.generator.generate_benchmark`)."""
    bench = generate_benchmark(regime, small=small, seed=seed, errors=errors, views=views,
                               per_view=per_view)
    if share:
        train = bench.corrupted[share]
        misleading = bench.labels[share]["misleading"].to_numpy() == 1
    else:
        train, misleading = bench.clean, np.zeros(len(bench.clean), dtype=bool)
    base, _ = fit_policy(train, policy_name, seed=seed,
                         **(derivation_for(False) if as_clean or stop else {}))
    before = pcr(base.predict(bench.test.states), bench.test.actions)
    oracle = before
    if misleading.any():
        clean_policy, _ = fit_policy(train.subset(~misleading), policy_name, seed=seed)
        oracle = pcr(clean_policy.predict(bench.test.states), bench.test.actions)
    name = "+".join(errors) if len(errors) < len(ERROR_KINDS) else "all"
    variants = [(str(rounds), AutoOptions(rounds=rounds), base) for rounds in (1, most_rounds)]
    if stop:
        anchor, _ = split_reference(bench.reference, AutoOptions().validation_share, seed)
        stopped, report = fit_policy(train, policy_name, seed=seed, held_out=anchor,
                                     **derivation_for(False))
        print(f"  stopped early at {report.iterations} iterations", flush=True)
        options = AutoOptions(rounds=most_rounds)
        variants = [("as clean", options, base), ("stopped early", options, stopped)]
    if alphas:
        options = AutoOptions(rounds=most_rounds)
        variants = [("default alphas", options, base),
                    ("alphas " + ",".join(f"{a:g}" for a in alphas),
                     replace(options, alphas=tuple(alphas)), base)]
    if lag_rules:
        options = AutoOptions(rounds=most_rounds)
        variants = [("lag gaussian", replace(options, lag_rule="gaussian"), base),
                    ("lag teacher", replace(options, lag_rule="teacher"), base)]
    if without_sides:
        options = AutoOptions(rounds=most_rounds)
        asked = replace(options, candidates=(*options.candidates, "sides", "sides+cv"))
        variants = [("without sides", options, base),
                    ("with sides", asked, base)][-1 if sides_only else 0:]
    if kinematic_rules:
        options = AutoOptions(rounds=most_rounds)
        variants = [("kinematic gaussian", replace(options, kinematic_rule="gaussian"), base),
                    ("kinematic teacher", replace(options, kinematic_rule="teacher"), base)]
    if criteria:
        options = AutoOptions(rounds=most_rounds)
        sides = replace(options, criterion="log",
                        candidates=(*options.candidates, "sides", "sides+cv"))
        variants = [*((f"criterion {c}", replace(options, criterion=c), base)
                      for c in ("squared", "log")), ("criterion log, sides", sides, base)]
    if put_back:
        variants = [(f"put back {q:g}", replace(base_options, put_back=q), base)
                    for q in put_back]
    if acquit:
        variants = [(f"acquit {a}", replace(base_options, acquit=a == "on"), base)
                    for a in acquit]
    if view_misfits:
        variants = [(f"misfits {v}", replace(base_options, view_misfits=v), base)
                    for v in view_misfits]
    if placebos is not None:
        variants = [(f"placebos {p}", replace(base_options, placebos=p), base)
                    for p in placebos]
    if gain_bounds:
        variants = [("one-se" if b is None else f"gain bound {b:g}",
                     replace(base_options, gain_bound=b), base) for b in gain_bounds]
    rows = []
    for variant, options, policy in variants:
        row = {"regime": regime, "errors": name if share else "clean", "share": share,
               "seed": seed, "variant": variant, "n_train": len(train),
               "n_misleading": int(misleading.sum()),
               "pcr_before": before, "pcr_oracle": oracle}
        row |= judged(train, misleading, bench, policy_name, seed, options, before, oracle,
                      policy)
        rows.append(row)
        print("  ".join(f"{k}={cell(v)}" for k, v in row.items()), flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--regimes", nargs="+", default=["sessions"])
    parser.add_argument("--kinds", nargs="+", default=list(ERROR_KINDS), choices=ERROR_KINDS)
    parser.add_argument("--shares", nargs="+", type=float, default=[0.08, 0.32])
    parser.add_argument("--clean-seeds", nargs="*", type=int, default=[0, 1, 2])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy", default="nao-imitation")
    parser.add_argument("--rounds", type=int, default=AutoOptions().rounds,
                        help="the most rounds compared with choosing once")
    parser.add_argument("--no-mixed", action="store_true")
    parser.add_argument("--mixed-only", action="store_true", help="only the mixture of --kinds")
    parser.add_argument("--full", action="store_true", help="the paper's sizes (7200 training)")
    parser.add_argument("--as-clean", action="store_true",
                        help="derive theta_hat as `clean` does for auto (float32, no polish)")
    parser.add_argument("--stop-early", action="store_true",
                        help="compare theta_hat as `clean` derives it with theta_hat stopped "
                        "early on the anchor half of the reference set, both with --rounds")
    parser.add_argument("--alphas", nargs="+", type=float,
                        help="compare auto's alphas with these, both with --rounds")
    parser.add_argument("--lag-rules", action="store_true",
                        help="compare temporal's normal null with the teacher's zero point")
    parser.add_argument("--kinematic-rules", action="store_true",
                        help="compare the kinematic chi-square rule with the teacher's tail")
    parser.add_argument("--sides", action="store_true",
                        help="compare auto's candidates with them and sides, sides+cv")
    parser.add_argument("--sides-only", action="store_true",
                        help="with --sides: only auto with the sides candidate")
    parser.add_argument("--criteria", action="store_true",
                        help="compare the squared validation criterion with the log one (and "
                        "it with sides, sides+cv)")
    parser.add_argument("--put-back", nargs="+", type=float,
                        help="auto (--rounds, --criterion, --with-sides) putting back at each of "
                        "these quantiles of the teacher's held-out losses")
    parser.add_argument("--criterion", default=AutoOptions().criterion,
                        help="with --put-back: the validation criterion")
    parser.add_argument("--with-sides", action="store_true",
                        help="with --put-back: sides and sides+cv among the candidates")
    parser.add_argument("--gain-bounds", nargs="+",
                        help="auto (--rounds, --criterion) with each first-round gain bound in "
                        "standard errors ('none': the one-standard-error rule alone)")
    parser.add_argument("--placebos", nargs="+", type=int,
                        help="auto (--rounds, --criterion) with each count of placebo re-fits")
    parser.add_argument("--acquit", nargs="+", choices=("off", "on"),
                        help="compare auto without and with the views' kinematic acquittal")
    parser.add_argument("--view-misfits", nargs="+", choices=("row", "moment"),
                        help="compare these rules of the kinematic candidates with views")
    parser.add_argument("--views", type=int, default=1, help="camera views of each moment")
    parser.add_argument("--per-view", action="store_true",
                        help="one-image errors on single views, the shares counting rows")
    parser.add_argument("--csv", help="write every row here")
    args = parser.parse_args()
    base_options = AutoOptions(rounds=args.rounds, criterion=args.criterion)
    if args.with_sides:
        base_options = replace(base_options,
                               candidates=(*base_options.candidates, "sides", "sides+cv"))
    start = time.perf_counter()
    rows = []
    for regime in args.regimes:
        # iid's demonstrations are single recordings: no later frame to lag behind.
        kinds = [kind for kind in args.kinds if not (kind == "lag" and regime == "iid")]
        sets = [] if args.mixed_only else [
            ((kind,), share, args.seed) for kind in kinds for share in args.shares]
        if not args.no_mixed and len(kinds) > 1:
            sets += [(tuple(kinds), share, args.seed) for share in args.shares]
        sets += [(("glitch",), 0.0, seed) for seed in args.clean_seeds]
        for errors, share, seed in sets:
            rows += study_set(regime, errors, share, seed, args.policy, args.rounds,
                              small=not args.full, as_clean=args.as_clean,
                              stop=args.stop_early, alphas=args.alphas,
                              lag_rules=args.lag_rules,
                              kinematic_rules=args.kinematic_rules,
                              without_sides=args.sides, sides_only=args.sides_only,
                              criteria=args.criteria, put_back=args.put_back,
                              base_options=base_options, views=args.views,
                              per_view=args.per_view, placebos=args.placebos,
                              view_misfits=args.view_misfits, acquit=args.acquit,
                              gain_bounds=None if not args.gain_bounds else [
                                  None if b == "none" else float(b) for b in args.gain_bounds])
    table = pd.DataFrame(rows)
    for column in ("precision", "recall", "gap_recovered"):
        table[column] = pd.to_numeric(table[column])
    summary = []
    for (regime, variant), group in table.groupby(["regime", "variant"]):
        clean = group[group["errors"] == "clean"]
        errs = group[group["errors"] != "clean"]
        lost = (clean["n_removed"] / clean["n_train"]).mean() if len(clean) else None
        summary.append({
            "regime": regime, "variant": variant,
            "clean_lost": lost,
            "precision_8": errs[errs["share"] == 0.08]["precision"].mean(),
            "precision_32": errs[errs["share"] == 0.32]["precision"].mean(),
            "recall_32": errs[errs["share"] == 0.32]["recall"].mean(),
            "gap_32": errs[errs["share"] == 0.32]["gap_recovered"].mean(),
            "gap_all": errs["gap_recovered"].mean(),
            "refits": group["refits"].mean(),
            "seconds": group["seconds"].mean(),
        })
    print()
    print(pd.DataFrame(summary).to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    print(f"total {time.perf_counter() - start:.0f} s")
    if args.csv:
        with atomic_path(args.csv) as tmp:
            table.to_csv(tmp, index=False)


if __name__ == "__main__":
    main()
