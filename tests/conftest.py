"""Shared fixtures: seeded shapes and cached analyses (they cost seconds each), the
integration fixtures (``tests/fixtures/service_fixtures.py``, a plugin: ``env``,
``workers``, ``settings``, ``client``, ``sphere``, ``cube``, ``live_url``) and a
deterministic Hypothesis (the ``derandomized`` profile: the same examples every run).
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings as hypothesis_settings

# the fixtures' modules (service_testkit, service_fixtures) import by name
sys.path.insert(0, str(Path(__file__).resolve().parent / "fixtures"))

from hks import AnalysisParams, analyze_points
from synthetic import shapes

pytest_plugins = ["service_fixtures"]

hypothesis_settings.register_profile("derandomized", derandomize=True, database=None)
hypothesis_settings.load_profile("derandomized")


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
