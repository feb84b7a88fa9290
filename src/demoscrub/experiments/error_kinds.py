"""The error-kind study: curation judged by the policy it produces, per kind of recording error.

For every regime, error kind (each alone, and all mixed) and misleading share of the generated
benchmark: derive the policy on the corrupted training set, score it with each detector, handle the
scores with Algorithm 1 (at the alpha the ``auto`` detector chose, 0.10 for the others), derive the
policy again on what is kept, and compare its test PCR with the policy derived on the corrupted set
and with the oracle's (derived without exactly the misleading demonstrations). Also: AUROC and
average precision of the scores, the precision and recall of the removal, the share of the PCR gap
recovered, AUROC within strata of equal episode length (curation metrics can mostly detect episode
length), and the recall of each kind in a mixture. Beside the study's policy, other policies can be
compared on the same sets, each with its own detectors (:data:`WITHOUT_GRADIENTS`: the seed paper's
future work), each re-derived and judged against its own oracle.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd
from sklearn.metrics import roc_auc_score

from demoscrub.detectors.registry import detect
from demoscrub.experiments.generator import ERROR_KINDS, check_errors, generate_benchmark
from demoscrub.handling import algorithm1
from demoscrub.metrics import detection_quality, gap_recovered, pcr
from demoscrub.policies.fit import fit_policy
from demoscrub.progress import progress_bar

#: Policies without gradients and the detectors compared on them: the exact Shapley value of the
#: k-NN policy, and the forest's cross-validated residual.
WITHOUT_GRADIENTS: dict[str, tuple[str, ...]] = {
    "knn": ("knn-shapley",),
    "forest": ("cv-residual",),
}
#: The paper's threshold, for detectors that choose none.
PAPER_ALPHA = 0.10
STUDY_DETECTORS = ("paper", "cv-residual", "auto")
#: The least PCR gap (points) worth a share recovered; smaller and the errors cost nothing.
LEAST_GAP = 2.0


def length_controlled_auroc(suspicion, misleading, episodes) -> float | None:
    """AUROC within groups of rows whose episodes have the same length, averaged weighted by the
    misleading rows of each group: a score that only detected episode length would get 0.5."""
    lengths = pd.Series(episodes).map(pd.Series(episodes).value_counts()).to_numpy()
    total, weight = 0.0, 0
    for length in np.unique(lengths):
        group = lengths == length
        bad = misleading[group]
        if bad.any() and not bad.all():
            total += roc_auc_score(bad, suspicion[group]) * bad.sum()
            weight += int(bad.sum())
    return total / weight if weight else None


def study_rows(
    regime: str,
    errors: tuple[str, ...],
    shares: Sequence[float],
    detectors: Sequence[str],
    *,
    small: bool,
    seed: int,
    policy: str,
    bar,
    views: int = 1,
    per_view: bool = False,
) -> list[dict]:
    """One row per share and detector for one regime and mixture of error kinds, each moment
    seen by ``views`` cameras (with ``per_view`` one-image errors on single views)."""
    bench = generate_benchmark(regime, small=small, seed=seed, errors=errors, views=views,
                               per_view=per_view)
    rows = []
    for share in shares:
        train = bench.corrupted[share]
        labels = bench.labels[share]
        misleading = labels["misleading"].to_numpy() == 1
        kinds = labels["kind"].fillna("").to_numpy()
        start = time.perf_counter()
        base, _ = fit_policy(train, policy, seed=seed)
        oracle, _ = fit_policy(train.subset(~misleading), policy, seed=seed)
        derive_seconds = time.perf_counter() - start
        before, best = pcr(base.predict(bench.test.states), bench.test.actions), pcr(
            oracle.predict(bench.test.states), bench.test.actions
        )
        for name in detectors:
            start = time.perf_counter()
            scores = detect(name, base, train, bench.reference, seed=seed, quiet=True)
            seconds = time.perf_counter() - start
            alpha = scores.diagnostics.get("alpha", PAPER_ALPHA)
            handling = algorithm1(scores.score, alpha)
            after = before
            if len(handling.removed):
                kept, _ = fit_policy(train.subset(handling.kept), policy, seed=seed)
                after = pcr(kept.predict(bench.test.states), bench.test.actions)
            quality = detection_quality(-scores.score, misleading, handling.removed)
            removed = np.zeros(len(train), dtype=bool)
            removed[handling.removed] = True
            row = {
                "regime": regime,
                "errors": "+".join(errors) if len(errors) < len(ERROR_KINDS) else "all",
                "share": share,
                "views": views,
                "policy": policy,
                "detector": scores.diagnostics.get("chosen", name) if name == "auto" else name,
                "auto": name == "auto",
                "alpha": alpha,
                "auroc": quality.auroc,
                "auroc_length_controlled": length_controlled_auroc(
                    -scores.score, misleading, train.episodes
                ),
                "average_precision": quality.average_precision,
                "n_misleading": int(misleading.sum()),
                "n_removed": quality.n_removed,
                "precision": quality.precision,
                "recall": quality.recall,
                "pcr_before": before,
                "pcr_after": after,
                "pcr_oracle": best,
                "gap_recovered": gap_recovered(before, after, best, LEAST_GAP),
                "seconds": seconds,
                "derive_seconds": derive_seconds,
            }
            for kind in errors if len(errors) > 1 else ():
                of_kind = kinds == kind
                row[f"recall_{kind}"] = float(removed[of_kind].mean()) if of_kind.any() else None
            rows.append(row)
            bar.advance()
    return rows


def error_kind_table(
    regimes: Sequence[str] = ("iid", "sessions"),
    kinds: Sequence[str] = ERROR_KINDS,
    shares: Sequence[float] = (0.08, 0.32),
    detectors: Sequence[str] = STUDY_DETECTORS,
    *,
    mixed: bool = True,
    small: bool = True,
    seed: int = 0,
    policy: str = "nao-imitation",
    compared: Mapping[str, Sequence[str]] | None = None,
    quiet: bool = True,
    views: int = 1,
    alone: bool = True,
    per_view: bool = False,
) -> pd.DataFrame:
    """The study's table (module docstring): one row per regime, mixture, share, policy and
    detector. Each kind is run alone, and with ``mixed`` all of a regime's kinds together;
    ``compared`` adds other policies, each with its detectors, on the same sets; every moment is
    seen by ``views`` cameras (``per_view``: one-image errors on single views,
    :func:`~demoscrub.experiments.generator.generate_benchmark`); ``alone=False`` runs only the
    mixture."""
    blocks = [(policy, tuple(detectors)), *((p, tuple(d)) for p, d in (compared or {}).items())]
    jobs = []
    for regime in regimes:
        available = [k for k in kinds if not (regime == "iid" and k == "lag")]
        jobs += [(regime, check_errors((k,), regime)) for k in available if alone]
        if mixed and len(available) > 1:
            jobs.append((regime, check_errors(tuple(available), regime)))
    rows = []
    cells = len(jobs) * len(shares) * sum(len(names) for _, names in blocks)
    with progress_bar("error-kind study", cells, quiet) as bar:
        for regime, errors in jobs:
            for name, names in blocks:
                bar.update(info=f"{regime} {'+'.join(errors)} {name}")
                rows += study_rows(
                    regime, errors, shares, names, small=small, seed=seed, policy=name, bar=bar,
                    views=views, per_view=per_view,
                )
    return pd.DataFrame(rows)
