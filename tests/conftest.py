"""Shared fixtures: small generated demonstration sets with known misleading demonstrations."""

from __future__ import annotations

import importlib.util

import pytest

from demoscrub.experiments.synthetic import synthetic_sets as make_sets


@pytest.fixture
def small_sets():
    return make_sets()


#: Tests that talk NAOqi over the real ``qi`` package (demoscrub[nao]).
NEEDS_QI = pytest.mark.skipif(
    importlib.util.find_spec("qi") is None, reason="qi not installed (demoscrub[nao])"
)

__all__ = ["NEEDS_QI", "make_sets"]
