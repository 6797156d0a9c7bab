"""Part samplers: exact areas, points on the surface, uniform by area, seeded."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hks import HKSError
from synthetic import parts


def _box_sdf(p: np.ndarray, centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    q = np.abs(p - centre) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return outside + np.minimum(q.max(axis=1), 0.0)


def _rounded_sdf(p: np.ndarray, centre: np.ndarray, half: np.ndarray, r: float) -> np.ndarray:
    return _box_sdf(p, centre, half - r) - r


def _mesh_area(v: np.ndarray, f: np.ndarray) -> float:
    return float(
        0.5
        * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
    )


@pytest.mark.parametrize("r", [0.0, 0.1, 0.25, 0.6, 1.0])
def test_rounded_box_area_and_surface(r: float) -> None:
    s = parts.rounded_box(4000, size=(2.0, 2.0, 2.0), fillet_radius=r, seed=3)
    a = 2 - 2 * r
    exact = 6 * a * a + 2 * math.pi * r * 3 * a + 4 * math.pi * r * r
    assert s.area == pytest.approx(exact, rel=1e-12)
    assert s.area == pytest.approx(parts.rounded_box_area((2, 2, 2), r), rel=1e-12)
    # every sample on the Minkowski-rounded surface, normals = unit SDF gradients
    d = _rounded_sdf(s.surface, np.zeros(3), np.ones(3), r)
    assert np.abs(d).max() < 1e-12
    assert np.allclose(np.linalg.norm(s.normals, axis=1), 1.0)
    step = _rounded_sdf(s.surface + 1e-6 * s.normals, np.zeros(3), np.ones(3), r)
    assert np.allclose(step, 1e-6, atol=1e-9)
    if r == 0:
        assert np.all(s.kind == parts.FACE)


@pytest.mark.parametrize("r", [0.0, 0.1, 0.25])
def test_union_of_cubes_area_surface_and_normals(r: float) -> None:
    s = parts.union_of_cubes(6000, fillet_radius=r, seed=2)
    assert s.area == pytest.approx(parts.union_of_cubes_area(2.0, 1.0, r), rel=1e-12)
    if r == 0:
        assert s.area == pytest.approx(6 * 4 + 4 * 1)
    big = _rounded_sdf(s.surface, np.zeros(3), np.ones(3), r)
    small = _rounded_sdf(s.surface, np.array([0, 0, 1.5]), np.full(3, 0.5), r)
    union = np.minimum(big, small)
    conc = s.concave
    # points off the concave blend lie on one of the two (rounded) cubes and not
    # inside the other; blend points lie outside both, within the blend's reach
    assert np.abs(union[~conc]).max() < 1e-12
    if r > 0:
        assert conc.any()
        assert union[conc].min() > -1e-12
        assert union[conc].max() <= r * (math.sqrt(2) - 1) + 1e-12
        # on the blend, stepping along the normal by r reaches the rolling ball's centre,
        # which is r away from both cubes
        centre = s.surface[conc] + r * s.normals[conc]
        assert np.allclose(_rounded_sdf(centre, np.zeros(3), np.ones(3), r), r, atol=1e-9)
    else:
        assert not conc.any()
    assert np.allclose(np.linalg.norm(s.normals, axis=1), 1.0)


def test_union_area_against_mesh_and_patch_fractions() -> None:
    v, f = parts.union_of_cubes_mesh(edge_length=1 / 8)
    assert _mesh_area(v, f) == pytest.approx(28.0, rel=1e-12)
    # uniform by area: the share of points on the small cube's top face is its
    # share of the area (binomial, 5 standard deviations)
    n = 40000
    s = parts.union_of_cubes(n, seed=5)
    top = np.isclose(s.surface[:, 2], 2.0)
    p = 1.0 / 28.0
    assert abs(top.mean() - p) < 5 * math.sqrt(p * (1 - p) / n)
    bottom = np.isclose(s.surface[:, 2], -1.0)
    p = 4.0 / 28.0
    assert abs(bottom.mean() - p) < 5 * math.sqrt(p * (1 - p) / n)


def test_filleted_union_uniform_on_the_blends() -> None:
    r, n = 0.2, 60000
    s = parts.union_of_cubes(n, fillet_radius=r, seed=9)
    si = 1.0 - 2 * r
    torus = 4 * 0.5 * math.pi * r * r * (math.pi - 1)
    concave_cyl = 4 * 0.5 * math.pi * r * si
    p = (torus + concave_cyl) / s.area
    assert abs(s.concave.mean() - p) < 5 * math.sqrt(p * (1 - p) / n)
    # within the concave quarter tori the density follows the area element: the
    # fraction with horizontal distance from the axis below 1.5 r (cos phi > 1/2)
    # is the integral of (2r - r cos phi) over phi in [pi/3, pi/2] over the whole
    t = s.concave & (s.kind == parts.CORNER)
    corner_xy = np.sign(s.surface[t, :2]) * (0.5 - r)
    rho = np.linalg.norm(s.surface[t, :2] - corner_xy, axis=1)

    def integral(a: float, b: float) -> float:
        return 2 * (b - a) - (math.sin(b) - math.sin(a))

    frac = integral(math.pi / 3, math.pi / 2) / integral(0, math.pi / 2)
    m = t.sum()
    assert abs((rho > 1.5 * r).mean() - frac) < 5 * math.sqrt(frac * (1 - frac) / m)


def test_rounded_box_mesh_on_surface_with_the_exact_area() -> None:
    for r in (0.0, 0.3):
        v, f = parts.rounded_box_mesh(fillet_radius=r, edge_length=0.02)
        assert np.abs(_rounded_sdf(v, np.zeros(3), np.ones(3), r)).max() < 1e-12
        assert _mesh_area(v, f) == pytest.approx(parts.rounded_box_area((2, 2, 2), r), rel=2e-3)


def test_seeded_noise_and_features() -> None:
    a = parts.union_of_cubes(500, fillet_radius=0.1, noise=0.01, seed=4)
    b = parts.union_of_cubes(500, fillet_radius=0.1, noise=0.01, seed=4)
    c = parts.union_of_cubes(500, fillet_radius=0.1, noise=0.01, seed=5)
    assert np.array_equal(a.points, b.points)
    assert not np.array_equal(a.points, c.points)
    assert 0.005 < np.std(a.points - a.surface) < 0.015
    assert a.edges.shape == (24, 2, 3) and a.corners.shape == (16, 3)
    assert (~a.edge_convex).sum() == 4 and (~a.corner_convex).sum() == 4
    d, i = a.nearest_edge(np.array([[1.0, 1.0, 0.3]]))
    assert d[0] == pytest.approx(0.0) and not np.isnan(i[0])
    assert a.corner_distance(np.array([[1.0, 1.0, 1.0]]))[0] == pytest.approx(0.0)


def test_invalid_parameters() -> None:
    with pytest.raises(HKSError):
        parts.union_of_cubes(100, fillet_radius=0.3)  # beyond (B - s) / 4
    with pytest.raises(HKSError):
        parts.rounded_box(100, fillet_radius=1.5)
    with pytest.raises(HKSError):
        parts.rounded_box(100, noise=-1.0)
    assert parts.max_union_fillet(2.0, 1.0) == pytest.approx(0.25)
