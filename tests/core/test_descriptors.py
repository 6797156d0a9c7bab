"""Global descriptor: same part re-sampled/rotated/noised ranks nearest; scale modes."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from hks import AnalysisParams, analyze_points
from hks.descriptors import (
    DescriptorParams,
    GlobalDescriptor,
    IncompatibleDescriptorsError,
    InsufficientSpectrumError,
    descriptor_distance,
    descriptor_matrix,
    descriptor_of,
    global_descriptor,
    rank_descriptors,
    weighted_quantiles,
)
from synthetic import scans, shapes

PARAMS = AnalysisParams(n_eigenpairs=32)
FAMILIES = {
    "sphere": lambda n, s: shapes.sphere(n, seed=s),
    "cube": lambda n, s: shapes.cube(n, seed=s),
    "cylinder": lambda n, s: shapes.cylinder(n, seed=s),
    "torus": lambda n, s: shapes.torus(n, seed=s),
    "box": lambda n, s: shapes.box(n, size=(2.0, 1.0, 1.0), seed=s),
}


@functools.lru_cache(maxsize=16)
def library_descriptor(name: str):
    return descriptor_of(analyze_points(FAMILIES[name](2500, 0), PARAMS))


def variant(name: str, *, n: int, seed: int, noise: float = 0.0, scale: float = 1.0):
    rng = np.random.default_rng(seed)
    p = FAMILIES[name](n, seed)
    diag = float(np.linalg.norm(np.ptp(p, axis=0)))
    p = p + rng.normal(0.0, noise * diag, p.shape)
    p = scale * p @ scans.random_rotation(seed).T + rng.uniform(-50, 50, 3)
    return p[rng.permutation(n)]


@pytest.mark.parametrize("name", list(FAMILIES))
def test_resampled_rotated_noised_copy_ranks_first(name):
    lib = [library_descriptor(f) for f in FAMILIES]
    q = descriptor_of(analyze_points(variant(name, n=3500, seed=11, noise=0.005), PARAMS))
    order, dist = rank_descriptors(q.vector(), descriptor_matrix(lib))
    assert list(FAMILIES)[order[0]] == name
    assert dist[1] > 1.5 * dist[0]  # a clear margin to the next family


def test_scale_invariant_mode():
    cube = library_descriptor("cube")
    big = descriptor_of(analyze_points(variant("cube", n=2500, seed=5, scale=10.0), PARAMS))
    others = [library_descriptor(f) for f in FAMILIES if f != "cube"]
    d_si = descriptor_distance(cube, big, scale_invariant=True)
    assert all(d_si < descriptor_distance(o, big, scale_invariant=True) for o in others)
    assert descriptor_distance(cube, big) > d_si  # size counts outside that mode


def test_deterministic_and_serialisable():
    pts = FAMILIES["torus"](2000, 3)
    a = descriptor_of(analyze_points(pts, PARAMS))
    b = descriptor_of(analyze_points(pts, PARAMS))
    np.testing.assert_array_equal(a.vector(), b.vector())
    c = GlobalDescriptor.from_dict(a.as_dict())
    np.testing.assert_array_equal(a.vector(), c.vector())
    assert descriptor_distance(a, c) == 0.0


def test_errors_and_quantiles():
    res = analyze_points(FAMILIES["sphere"](800, 1), AnalysisParams(n_eigenpairs=12))
    with pytest.raises(InsufficientSpectrumError):
        descriptor_of(res)
    small = global_descriptor(
        res.eigenvalues, res.eigenvectors, res.mass, params=DescriptorParams(n_eigenvalues=8)
    )
    with pytest.raises(IncompatibleDescriptorsError):
        descriptor_distance(small, library_descriptor("sphere"))
    # duplicating every sample (half the weight each) leaves weighted quantiles unchanged
    x = np.array([3.0, 1.0, 2.0])
    w = np.array([1.0, 2.0, 1.0])
    q = np.array([0.1, 0.5, 0.9])
    np.testing.assert_allclose(
        weighted_quantiles(x, w, q),
        weighted_quantiles(np.repeat(x, 2), np.repeat(w, 2) / 2, q),
        atol=0.3,
    )
