"""Shared fixtures: seeded shapes and cached analyses (they cost seconds each)."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from hks import AnalysisParams, analyze_points
from synthetic import shapes


@functools.lru_cache(maxsize=8)
def _sphere_analysis(n: int, k: int, seed: int):
    return analyze_points(shapes.sphere(n, seed=seed), AnalysisParams(n_eigenpairs=k))


@pytest.fixture(scope="session")
def sphere_analysis():
    """``sphere_analysis(n, k=100, seed=0)`` -> cached AnalysisResult of the unit sphere."""

    def get(n: int, k: int = 100, seed: int = 0):
        return _sphere_analysis(n, k, seed)

    return get


@pytest.fixture()
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
