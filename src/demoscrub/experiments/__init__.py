"""Benchmarks: the simulated Nao behaviour-imitation task of the paper (behaviours, performer and
camera, generated training, reference and test sets)."""

from demoscrub.experiments.generator import (
    MISLEADING_SHARES,
    REGIMES,
    NaoBenchmark,
    generate_benchmark,
    write_benchmark,
)

__all__ = ["MISLEADING_SHARES", "REGIMES", "NaoBenchmark", "generate_benchmark", "write_benchmark"]
