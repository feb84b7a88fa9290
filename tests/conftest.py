"""Shared fixtures: small generated demonstration sets with known misleading demonstrations."""

from __future__ import annotations

import pytest

from demoscrub.experiments.synthetic import synthetic_sets as make_sets


@pytest.fixture
def small_sets():
    return make_sets()


__all__ = ["make_sets"]
