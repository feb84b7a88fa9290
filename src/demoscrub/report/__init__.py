"""The reproduction report: the paper's experiments (:mod:`demoscrub.experiments.reproduce`)
rendered into pages (:mod:`demoscrub.report.pages`) and figures
(:mod:`demoscrub.report.figures`)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

from demoscrub.detectors.registry import DEFAULT_DETECTOR, DETECTORS
from demoscrub.errors import DemoscrubError, check_choice
from demoscrub.experiments.error_kinds import WITHOUT_GRADIENTS
from demoscrub.experiments.generator import DEFAULT_REGIMES, REGIMES
from demoscrub.experiments.paper import FULL, QUICK
from demoscrub.experiments.reproduce import check_error_kinds, run_regimes
from demoscrub.policies.models import POLICIES
from demoscrub.policies.nao_imitation import NaoImitationPolicy
from demoscrub.progress import progress_bar
from demoscrub.report.pages import headline_json, headline_text, render_figures, write_report

__all__ = ["headline_json", "headline_text", "reproduce", "write_report"]


def reproduce(
    out_dir: str | Path,
    *,
    regimes: Sequence[str] = DEFAULT_REGIMES,
    quick: bool = False,
    seed: int = 0,
    policy: str = NaoImitationPolicy.name,
    detector: str = DEFAULT_DETECTOR,
    error_kinds: Sequence[str] | None = None,
    compare_policies: bool = False,
    quiet: bool = False,
    command: str = "demoscrub reproduce",
) -> dict[str, dict]:
    """Run every experiment for ``regimes`` and write the report into ``out_dir``.

    ``quick`` uses the small benchmark (720 / 240 / 240 demonstrations) and smaller training
    budgets. ``error_kinds`` adds the error-kind study
    (:func:`~demoscrub.experiments.error_kinds.error_kind_table`) for these kinds, each alone and
    all mixed, on the small sets; ``compare_policies`` adds to it the policies without gradients
    with their detectors (:data:`~demoscrub.experiments.error_kinds.WITHOUT_GRADIENTS`). Returns
    the results per regime (what :func:`headline_text` summarises).
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise DemoscrubError(f"--out {out_dir}: exists and is not a folder")
    for regime in regimes:
        check_choice("regime", regime, REGIMES)
    check_choice("policy", policy, POLICIES)
    check_choice("detector", detector, DETECTORS)
    if error_kinds is not None:
        error_kinds = check_error_kinds(error_kinds, regimes)
    elif compare_policies:
        raise DemoscrubError("comparing policies is part of the error-kind study: give the "
                             "error kinds too (--errors)")
    settings = QUICK if quick else FULL
    start = time.perf_counter()
    runs = run_regimes(regimes, settings=settings, seed=seed, policy=policy, detector=detector,
                       render=render_figures, detector_study=not quick,
                       error_kinds=error_kinds or (),
                       compared=WITHOUT_GRADIENTS if compare_policies else None, quiet=quiet)
    meta = {
        "command": command,
        "seconds": time.perf_counter() - start,
        "quick": quick,
        "regimes": list(regimes),
        "detector_study": "skipped" if quick else "ran",
        "error_kinds": None if error_kinds is None else list(error_kinds),
        "compared_policies": sorted(WITHOUT_GRADIENTS) if compare_policies else [],
    }
    with progress_bar("writing the report", total=1, quiet=quiet) as bar:
        write_report(out_dir, runs.results, meta, runs.images, runs.detector_table,
                     runs.error_kind_table)
        bar.advance()
    return runs.results


