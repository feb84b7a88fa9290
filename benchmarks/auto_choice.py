"""How `auto` chooses, judged by the policies its proposals give: per generated set (regime, error
kinds, misleading share; clean sets at several seeds), every proposal's removal (size, precision,
recall), its held-out reference loss against removing nothing (in standard errors) and the test
PCR of its warm-started re-fit; then what each choice rule picks from the same proposals:

- ``one-se``: the fewest removals within one standard error of the best validation loss (the
  rule `auto` used through session 5);
- ``confirmed``: ``one-se`` on one half of the validation episodes, standing only if it lowers
  the other half's loss against removing nothing; the median by size of the choices of both
  halves of five seeded halvings (``select.choose_confirmed``);
- ``z2``: ``one-se`` among the removals that beat removing nothing by two standard errors;
- ``gated``: the same, among the removals that beat removing nothing by more than the one-sided
  Bonferroni bound z(0.05 / K) standard errors, K the number of removals proposed (none beating
  it: remove nothing);
- ``best``: the lowest validation loss.

Every re-fit is judged by `auto`'s default criterion (the mean of log(1 + L / c)), on the
validation half of the reference set as `auto` judges (``--judges half``), or on the whole set
(``whole``: the anchor half too, whose rows set the candidates' tolerances; neither half is ever
trained on); with both, every rule is applied to each, the second's rules named ``whole ...``.

Every rule is applied to the proposals of each candidate set of ``--subsets`` (``default``: the
default candidates; ``with-cv-forest``: and the forest's ``cv-forest``, a default in session 8;
``all``: and ``cv-forest+cv``; ``no-jitter``: the defaults without ``jitter`` and ``jitter+cv``,
session 10's), so one run compares the candidate sets on the same re-fits.

``--tolerance gaussian`` scores the residual candidates with the chi-square rule alone, as
`auto` did through session 9; the default widens it to the tail of the teacher's held-out losses
(``residual.tail_scale``), as `auto` does now.

Test data is only read to judge; no rule sees it. Writes the per-proposal rows with ``--csv``.

    .venv/bin/python benchmarks/auto_choice.py [--regimes sessions] [--kinds glitch lag] [--csv f]
"""

from __future__ import annotations

import argparse
import pickle
import time
from dataclasses import replace

import numpy as np
import pandas as pd
from error_kinds import cell  # the sibling script (benchmarks/ is on the path when run)

from demoscrub.atomic import atomic_path
from demoscrub.detectors.residual import demonstration_losses
from demoscrub.detectors.select import (
    CANDIDATES,
    DEFAULT_CANDIDATES,
    AutoOptions,
    candidate_scores,
    choose,
    choose_confirmed,
    choose_gated,
    choose_tiered,
    criterion_losses,
    propose,
    split_reference,
    standard_error,
    validation_clusters,
)
from demoscrub.experiments.generator import ERROR_KINDS, check_errors, generate_benchmark
from demoscrub.metrics import gap_recovered, pcr
from demoscrub.policies.fit import derivation_for, fit_policy, policy_l2, refit_model
from demoscrub.policies.io import TrainedPolicy

RULES = ("one-se", "confirmed", "z2", "gated", "best")
#: The candidates given chi-square versions beside the teacher's under ``--tolerance both``, and
#: the suffix of their names.
WITH_GAUSSIAN = ("residual", "refit-residual", "cv-residual", "cv-combined")
GAUSSIAN = "/gaussian"
#: The candidates that judge losses, and the suffix of their names under ``--view-losses both``
#: where each view's own losses are judged (``AutoOptions.view_losses="row"``).
LOSS_CANDIDATES = ("residual", "refit-residual", "cv-residual", "cv-episode", "cv-combined",
                   "kinematic+cv", "sides+cv", "temporal+cv", "jitter+cv", "views+cv",
                   "cv-moment")
ROW = "/row"


SUBSETS = {
    "default": DEFAULT_CANDIDATES,
    "with-cv-forest": (*DEFAULT_CANDIDATES, "cv-forest"),
    "all": CANDIDATES,
    "union": (*DEFAULT_CANDIDATES, *(f"{name}{GAUSSIAN}" for name in WITH_GAUSSIAN)),
    "rows": tuple(f"{n}{ROW}" if n in LOSS_CANDIDATES else n for n in DEFAULT_CANDIDATES),
    "no-jitter": tuple(n for n in DEFAULT_CANDIDATES if n not in ("jitter", "jitter+cv")),
}


def restricted(proposals, names):
    """The removals (keys) that a detector in ``names``, or removing nothing, proposes."""
    return [key for key, pairs in proposals.items()
            if key == () or any(name in names for name, _ in pairs)]


def picks_of(losses, removed, clusters, seed=0, proposals=None):
    """What each rule picks from ``losses`` (``tiered`` and ``one-se-teacher`` where
    ``proposals`` hold chi-square versions of the widened candidates)."""
    extra = {}
    if proposals is not None and any(GAUSSIAN in n for pairs in proposals.values()
                                     for n, _ in pairs):
        teacher = [k for k in restricted(proposals, DEFAULT_CANDIDATES) if k in losses]
        extra = {"one-se-teacher": choose({k: losses[k] for k in teacher}, removed, clusters),
                 "tiered": choose_tiered(losses, removed, teacher, clusters)}
    return extra | {
        "one-se": choose(losses, removed, clusters),
        "confirmed": choose_confirmed(losses, removed, clusters, seed=seed),
        "z2": choose_gated(losses, removed, clusters, bound=2.0),
        "gated": choose_gated(losses, removed, clusters),
        "best": min(losses, key=lambda k: losses[k].mean()),
    }


def refit_pcr(base: TrainedPolicy, train, keep, judged, test, options, l2):
    """(the losses of every set of ``judged``, test PCR) of a warm-started re-fit on the rows
    ``keep``."""
    module, _ = refit_model(base.module, train.states[keep], train.actions[keep], l2=l2,
                            max_iter=options.refit_max_iter)
    policy = TrainedPolicy(module, base.state_names, base.action_names, base.limiting_filter)
    losses = {name: demonstration_losses(module, demos.states, demos.actions, options.batch_size)
              for name, demos in judged.items()}
    return losses, pcr(policy.predict(test.states), test.actions)


def judged_sets(reference, options, seed):
    """(anchor, {``half``: the validation part, ``whole``: the whole reference set}): ``half``
    judges as `auto` does; ``whole`` also judges on the anchor, whose rows set the candidates'
    tolerances but, like the validation part's, were never trained on."""
    anchor, validation = split_reference(reference, options.validation_share, seed)
    return anchor, {"half": validation, "whole": reference}


def criterion(losses, base_losses, criterion_name):
    """Each row's share of the criterion (``select.criterion_losses``), the knee from the
    losses of theta_hat, ``base_losses``."""
    if criterion_name == "squared":
        return losses
    return criterion_losses(losses, max(float(np.median(base_losses)), np.finfo(float).tiny))


def study_set(regime, errors, share, seed, policy_name, bench=None, keep=None, refit_iter=None,
              retrain=False, subsets=("default",), views=1, small=True, alphas=None,
              tolerance="teacher", judges=("half",), view_losses="moment"):
    """Per-proposal rows and per-rule rows for one set; ``keep`` (a list) gets the raw evidence:
    every proposal's detectors, mask, validation losses and re-fit PCR."""
    bench = bench or generate_benchmark(regime, small=small, seed=seed, errors=errors, views=views)
    train = bench.clean if share == 0 else bench.corrupted[share]
    misleading = (np.zeros(len(train), bool) if share == 0
                  else bench.labels[share]["misleading"].to_numpy() == 1)
    names = sorted({name for subset in subsets for name in SUBSETS[subset]
                    if name in CANDIDATES}, key=CANDIDATES.index)
    options = AutoOptions(candidates=tuple(names),
                          view_losses="moment" if view_losses == "both" else view_losses,
                          **({} if refit_iter is None else {"refit_max_iter": refit_iter}),
                          **({} if alphas is None else {"alphas": tuple(alphas)}))
    start = time.perf_counter()
    base, _ = fit_policy(train, policy_name, seed=seed, **derivation_for(False))
    anchor, judged = judged_sets(bench.reference, options, seed)
    validation = judged["half"]
    scores = candidate_scores(base, train, anchor, options, seed, quiet=True,
                              validation=validation if tolerance != "gaussian" else None)
    if scores.contradicted is not None:
        raise SystemExit(f"{regime} {'+'.join(errors)} {share}: {int(scores.contradicted.sum())} "
                         "rows contradict their moment's other views, which `auto` removes in "
                         "every proposal; this study's rules do not model that: use "
                         "error_kinds.py --detectors auto for such sets")
    if tolerance == "both":  # the chi-square rule's proposals beside the teacher's, renamed
        plain = candidate_scores(base, train, anchor, options, seed, quiet=True)
        scores |= {f"{name}{GAUSSIAN}": plain[name] for name in WITH_GAUSSIAN if name in plain}
    if view_losses == "both":  # each view's own losses beside its moment's, renamed
        rows = candidate_scores(base, train, anchor, replace(options, view_losses="row"), seed,
                                quiet=True, validation=validation)
        scores |= {f"{name}{ROW}": rows[name] for name in LOSS_CANDIDATES if name in rows}
    proposals, masks = propose(scores, options.alphas, None, len(train))
    l2 = policy_l2(base)
    raw, pcrs = {}, {}
    for key, mask in masks.items():
        raw[key], pcrs[key] = refit_pcr(base, train, ~mask, judged, bench.test, options, l2)
    _, oracle = refit_pcr(base, train, ~misleading, judged, bench.test, options, l2)
    base_losses = {name: demonstration_losses(base.module, demos.states, demos.actions,
                                              options.batch_size)
                   for name, demos in judged.items()}
    by_judge = {name: {key: criterion(raw[key][name], base_losses[name], options.criterion)
                       for key in masks} for name in judges}
    clustered = {name: validation_clusters(judged[name]) for name in judges}
    losses, clusters = by_judge[judges[0]], clustered[judges[0]]
    none = losses[()]
    label = {"regime": regime, "errors": "+".join(errors) if share else "clean",
             "share": share, "seed": seed, "n_train": len(train),
             "n_misleading": int(misleading.sum())}
    rows = []
    for key, mask in masks.items():
        difference = none - losses[key]
        se = standard_error(difference, clusters)
        rows.append(label | {
            "proposal": " ".join(f"{n}@{a:g}" for n, a in proposals[key]),
            "n_removed": int(mask.sum()),
            "precision": float(misleading[mask].mean()) if mask.any() else None,
            "recall": float(mask[misleading].mean()) if misleading.any() else None,
            "gain_se": float(difference.mean() / se) if se > 0 else 0.0,
            "pcr": pcrs[key], "pcr_none": pcrs[()], "pcr_oracle": oracle,
        })
    if keep is not None:
        keep.append(label | {"proposals": proposals, "masks": masks, "losses": losses,
                             "pcrs": pcrs, "oracle": oracle, "misleading": misleading,
                             "clusters": clusters})
    removed = {key: int(mask.sum()) for key, mask in masks.items()}
    picks = {}
    for subset in subsets:
        keys = restricted(proposals, SUBSETS[subset])
        for judge in judges:
            chosen_by = picks_of({k: by_judge[judge][k] for k in keys}, removed,
                                 clustered[judge], seed, {k: proposals[k] for k in keys})
            prefix = "" if judge == judges[0] else f"{judge} "
            picks |= {(subset, prefix + rule): key for rule, key in chosen_by.items()}
    derived = {}

    def rederived(mask):
        """Test PCR of a policy derived afresh on the rows not in mask (float32 L-BFGS, as for
        every detector but ``paper``: a third of the float64 polished derivation's time)."""
        key = mask.tobytes()
        if key not in derived:
            policy, _ = fit_policy(train.subset(~mask), policy_name, seed=seed,
                                   **derivation_for(False))
            derived[key] = pcr(policy.predict(bench.test.states), bench.test.actions)
        return derived[key]

    chosen = []
    for (subset, rule), key in picks.items():
        mask = masks[key]
        full = {}
        if retrain:
            full = {"derived_none": rederived(masks[()]), "derived": rederived(mask),
                    "derived_oracle": rederived(misleading)}
            full["derived_gap"] = gap_recovered(full["derived_none"], full["derived"],
                                                full["derived_oracle"], 2.0)
        chosen.append(label | full | {
            "subset": subset, "rule": rule,
            "proposal": next((n for n, _ in proposals[key] if n in SUBSETS[subset]), "none"),
            "n_removed": int(mask.sum()),
            "precision": float(misleading[mask].mean()) if mask.any() else None,
            "recall": float(mask[misleading].mean()) if misleading.any() else None,
            "pcr_none": pcrs[()], "pcr": pcrs[key], "pcr_oracle": oracle,
            "gap_recovered": gap_recovered(pcrs[()], pcrs[key], oracle, 2.0),
            "refits": len(masks), "seconds": time.perf_counter() - start,
        })
    return rows, chosen


def choice(row) -> str:
    """A rule's name, with its candidate set's unless that is the default."""
    return row["rule"] if row["subset"] == "default" else f"{row['subset']} {row['rule']}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--regimes", nargs="+", default=["iid", "sessions"])
    parser.add_argument("--kinds", nargs="+", default=list(ERROR_KINDS), choices=ERROR_KINDS)
    parser.add_argument("--shares", nargs="+", type=float, default=[0.08, 0.32])
    parser.add_argument("--clean-seeds", nargs="*", type=int, default=[0, 1, 2])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy", default="nao-imitation")
    parser.add_argument("--no-mixed", action="store_true")
    parser.add_argument("--mixed-only", action="store_true", help="only the mixture of --kinds")
    parser.add_argument("--csv", help="write every proposal's row here")
    parser.add_argument("--rules-csv", help="write every rule's choice here")
    parser.add_argument("--evidence", help="pickle every set's raw evidence here")
    parser.add_argument("--refit-iter", type=int, help="L-BFGS iterations of each re-fit")
    parser.add_argument("--retrain", action="store_true",
                        help="also derive each rule's choice in full and report its test PCR")
    parser.add_argument("--subsets", nargs="+", default=["default"], choices=list(SUBSETS),
                        help="the candidate sets the rules choose among")
    parser.add_argument("--views", type=int, default=1, help="camera views of each moment")
    parser.add_argument("--alphas", nargs="+", type=float,
                        help="Algorithm 1's alphas each candidate proposes at (default auto's)")
    parser.add_argument("--full", action="store_true",
                        help="the paper-sized sets (7,200 training demonstrations), not the small")
    parser.add_argument("--tolerance", choices=("teacher", "gaussian", "both"), default="teacher",
                        help="the residual candidates' loss tolerance: widened to the tail of the "
                        "teacher's held-out losses (auto's default) or the chi-square rule alone")
    parser.add_argument("--view-losses", choices=("moment", "row", "both"), default="moment",
                        help="with camera views, what the loss candidates judge: each moment's "
                        "median loss (auto's default), each view's own, or both (subset rows)")
    parser.add_argument("--judges", nargs="+", choices=("half", "whole"), default=["half"],
                        help="what judges the re-fits: the validation half of the reference set "
                        "(auto's), the whole set; the first is also the per-proposal rows'")
    args = parser.parse_args()
    extra = {"refit_iter": args.refit_iter, "retrain": args.retrain, "judges": tuple(args.judges),
             "subsets": tuple(args.subsets), "views": args.views, "small": not args.full,
             "alphas": args.alphas, "tolerance": args.tolerance,
             "view_losses": args.view_losses}
    start = time.perf_counter()
    rows, chosen, evidence = [], [], []
    for regime in args.regimes:
        kinds = [k for k in args.kinds if not (regime == "iid" and k == "lag")]
        jobs = [] if args.mixed_only else [(k,) for k in kinds]
        jobs += [] if args.no_mixed or len(kinds) < 2 else [tuple(kinds)]
        for seed in args.clean_seeds:
            r, c = study_set(regime, ("glitch",), 0, seed, args.policy, keep=evidence, **extra)
            rows += r
            chosen += c
            print(f"{regime} clean seed {seed}: " + ", ".join(
                f"{choice(x)} {x['n_removed']}" for x in c), flush=True)
        for errors in jobs:
            errors = check_errors(errors, regime)
            bench = generate_benchmark(regime, small=not args.full, seed=args.seed,
                                       errors=errors, views=args.views)
            for share in args.shares:
                r, c = study_set(regime, errors, share, args.seed, args.policy, bench, evidence,
                                 **extra)
                rows += r
                chosen += c
                print(f"{regime} {'+'.join(errors)} {share:g}: " + ", ".join(
                    f"{choice(x)} {x['n_removed']} (prec {cell(x['precision'])}, pcr "
                    f"{x['pcr']:.1f}/{x['pcr_oracle']:.1f} from {x['pcr_none']:.1f})" for x in c),
                    flush=True)
    table = pd.DataFrame(chosen)
    table["choice"] = [choice(x) for _, x in table.iterrows()]
    choices = list(dict.fromkeys(table.choice))
    print()
    print("| regime | errors | share | seed | " + " | ".join(
        f"{r}: removed, precision, PCR" for r in choices) + " | none / oracle PCR |")
    print("|" + "---|" * (5 + len(choices)))
    for _, group in table.groupby(["regime", "errors", "share", "seed"], sort=False):
        first = group.iloc[0]
        cells = [f"{int(g.n_removed)}, {cell(g.precision)}, {g.pcr:.1f}"
                 for _, g in group.set_index("choice").loc[choices].iterrows()]
        print(f"| {first.regime} | {first.errors} | {first.share:g} | {first.seed} | "
              + " | ".join(cells) + f" | {first.pcr_none:.1f} / {first.pcr_oracle:.1f} |")
    print()
    for rule in choices:
        t = table[table.choice == rule]
        clean = t[t.share == 0]
        bad = t[t.share > 0]
        lost = 100 * clean.n_removed / clean.n_train
        print(f"{rule}: clean sets lose {lost.mean():.2f} % on average "
              f"(max {clean.n_removed.max()}); with errors mean PCR {bad.pcr.mean():.2f} "
              f"(none {bad.pcr_none.mean():.2f}, oracle {bad.pcr_oracle.mean():.2f}), mean "
              f"precision {bad.precision.mean():.3f}, mean removed {bad.n_removed.mean():.0f} "
              f"of {bad.n_misleading.mean():.0f} misleading")
        if "derived" in t:
            print(f"  derived in full: clean sets PCR {clean.derived.mean():.2f} (none "
                  f"{clean.derived_none.mean():.2f}); with errors PCR {bad.derived.mean():.2f} "
                  f"(none {bad.derived_none.mean():.2f}, oracle {bad.derived_oracle.mean():.2f}),"
                  f" gap recovered {bad.derived_gap.mean():.3f} (least "
                  f"{bad.derived_gap.min():.3f})")
    print(f"\n{time.perf_counter() - start:.0f} s")
    for path, frame in ((args.csv, pd.DataFrame(rows)), (args.rules_csv, table)):
        if path:
            with atomic_path(path) as target:
                frame.to_csv(target, index=False)
    if args.evidence:
        with atomic_path(args.evidence) as target, open(target, "wb") as out:
            pickle.dump(evidence, out)


if __name__ == "__main__":
    main()
