"""Sharp edges: areas and spectra across creases (issue 12), and clouds left untouched.

A block with two through-holes and a pocket (walls 7.8 spacings, every edge a
90 degree crease) and a ribbed plate (rib bases and tops), 20k area-uniform
points on their exact meshes (synthetic.cad_meshes), scaled to unit area.
Before the crease test (hks.creases) the planar stars near the edges lost
area and the operator was biased high: block area 0.967 and 7.1 % mean error
on 30 eigenvalues, ribbed plate 0.905 and 15.4 % (robust-laplacian on the
same points 4.4 % and 2.5 %); measured after (bench/accuracy.py, seed 1000):
block 1.0005 and 1.66 %, ribbed plate 0.999 and 3.95 %.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

pytest.importorskip("manifold3d")
pytest.importorskip("robust_laplacian")

import hks
from hks import creases
from hks.neighbors import local_frames
from synthetic import cad_meshes as cm
from synthetic.scans import random_rotation
from synthetic.shapes import cube, cylinder, sphere, torus

N = 20_000
N_EIG = 10


def _sample(mesh: cm.Mesh, n: int, seed: int) -> np.ndarray:
    pts, _ = cm.sample_on_mesh(mesh, n, seed=seed)
    return pts @ random_rotation(seed).T


@pytest.fixture(scope="module", params=["block", "ribbed plate"])
def creased_part(request: pytest.FixtureRequest) -> tuple[str, np.ndarray, hks.AnalysisResult]:
    build = {"block": cm.block_with_holes_and_pocket, "ribbed plate": cm.ribbed_plate}
    mesh, _ = cm.scaled_to_unit_area(build[request.param]())
    ref = cm.fem_eigenvalues(cm.refine_to_length(mesh, 0.012), N_EIG)
    return request.param, ref, hks.analyze_points(_sample(mesh, N, seed=3))


@pytest.mark.slow
def test_area_across_sharp_edges(creased_part: tuple[str, np.ndarray, hks.AnalysisResult]) -> None:
    name, _, res = creased_part
    # before: block 0.967, ribbed plate 0.905
    assert abs(res.diagnostics["area"] - 1.0) <= 0.02, (name, res.diagnostics["area"])


@pytest.mark.slow
def test_first_eigenvalues_across_sharp_edges(
    creased_part: tuple[str, np.ndarray, hks.AnalysisResult],
) -> None:
    name, ref, res = creased_part
    vals = res.eigenvalues[res.eigenvalues > 1e-6 * res.eigenvalues[-1]][:N_EIG]
    rel = np.abs(vals - ref) / ref
    assert rel.mean() <= 0.04, (name, np.round(rel, 3))


def test_a_curved_face_next_to_a_crease_keeps_its_area() -> None:
    """Closed cylinders: the side meets the caps at a 90 degree crease.

    On the crease rows of the curved side a neighbour on the point's own
    face lies s^2 / 2R off its plane and was unfolded as if across the edge:
    the area came out high, +0.15 to +0.42 % (mean +0.27 %) over three seeds
    of two cylinders; with those neighbours left in place -0.11 to +0.12 %
    (mean +0.01 %); abc4.stl (bench/accuracy.py) 1.014 -> 1.004.
    """
    errors = []
    for radius, height, n in ((0.5, 2.0, 8_000), (0.25, 1.0, 5_000)):
        true = 2 * math.pi * radius * (height + radius)
        for seed in (0, 1, 2):
            pts = cylinder(n, radius=radius, height=height, seed=seed)
            errors.append(hks.estimate_operator(pts).total_area / true - 1.0)
    assert abs(np.mean(errors)) <= 0.001, np.round(errors, 4)
    assert np.max(np.abs(errors)) <= 0.003, np.round(errors, 4)


def _noisy(build: Callable[[], np.ndarray], sigma: float, seed: int) -> Callable[[], np.ndarray]:
    def make() -> np.ndarray:
        pts = build()
        return pts + np.random.default_rng(seed).normal(0.0, sigma, pts.shape)

    return make


def _fillet() -> np.ndarray:
    mesh, _ = cm.scaled_to_unit_area(cm.filleted_box(0.08))
    return _sample(mesh, 8_000, seed=2)


NO_CREASE: dict[str, Callable[[], np.ndarray]] = {
    "sphere": lambda: sphere(4000, seed=1),
    "torus 3k": lambda: torus(3000, seed=0),
    "torus 8k": lambda: torus(8000, seed=0),
    "fillet r=0.08": _fillet,
    # noise 0.3 spacings on a curved sheet (spacing of 4k points on the unit sphere: 0.056)
    "noisy sphere": _noisy(lambda: sphere(4000, seed=2), 0.017, 2),
    # a flat square of 4k points (spacing 0.016), noise 0.3 spacings
    "noisy square": _noisy(
        lambda: np.column_stack([np.random.default_rng(4).random((4000, 2)), np.zeros(4000)]),
        0.005,
        4,
    ),
    # the corner tests' clouds: noise 0.4 spacings hides the edges' offsets
    "noisy cube 0": _noisy(lambda: cube(10_000, edge=2.0, seed=0), 0.02, 0),
    "noisy cube 3": _noisy(lambda: cube(10_000, edge=2.0, seed=3), 0.02, 3),
}


@pytest.mark.parametrize("name", list(NO_CREASE))
def test_clouds_without_a_clear_crease_are_left_untouched(
    name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Smooth sheets, however curved, and noisy ones find no crease; the operator is as before.

    A one-sided test (normals differ, the neighbour is off the plane) fires on
    a strongly curved tube (torus of 3k points: 70 % of the points) and a
    clearance of 10 noise spreads alone on its curvature (15 %); the offset
    must also clear 3 times what the point's own bending predicts.
    """
    pts = NO_CREASE[name]()
    found = creases.find_creases(pts, local_frames(pts, 24))
    assert not found.rows.any(), (name, int(found.rows.sum()))
    op = hks.estimate_operator(pts)

    def nothing(points: np.ndarray, frames: object) -> creases.Creases:
        return creases.Creases(np.zeros(points.shape[0], dtype=np.bool_), found.face_frames)

    monkeypatch.setattr(creases, "find_creases", nothing)
    plain = hks.estimate_operator(pts)
    assert np.array_equal(op.areas, plain.areas)
    assert (op.L != plain.L).nnz == 0 and np.array_equal(op.L.data, plain.L.data)


def test_a_clean_cube_has_its_edges_found_and_its_faces_left_alone() -> None:
    n = 8000
    pts = cube(n, edge=2.0, seed=5)
    spacing = math.sqrt(24.0 / n)
    to_edge = 1.0 - np.sort(np.abs(pts), axis=1)[:, 1]  # distance to the nearest edge
    rows = creases.find_creases(pts, local_frames(pts, 24)).rows
    assert rows[to_edge < spacing].mean() > 0.99
    assert not rows[to_edge > 8 * spacing].any()
    # the planar stars lose 15-35 % within half a spacing of an edge; the total
    # comes out 2 % short (measured 0.980 at 20k points), over the fold within 1 %
    op = hks.estimate_operator(pts)
    assert op.total_area == pytest.approx(24.0, rel=0.01)


def test_distances_over_a_fold_are_unfolded() -> None:
    """Two faces at 90 degrees: |p - q|^2 = s^2 + a^2 + b^2 becomes s^2 + (a + b)^2."""
    from scipy import sparse

    a, b, s = 0.3, 0.5, 0.2
    pts = np.array([[0.0, a, 0.0], [s, 0.0, b], [0.1, 0.2, 0.0]])  # face z=0, face y=0
    normals = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    rows = np.array([0, 0, 1, 2])
    cols = np.array([1, 2, 0, 0])
    d2 = np.sum((pts[cols] - pts[rows]) ** 2, axis=1)
    g = sparse.csr_matrix((d2, (rows, cols)), shape=(3, 3))
    out = creases.unfolded_distances(pts, g, normals, np.array([True, False, False]))
    assert out[0, 1] == pytest.approx(s**2 + (a + b) ** 2)
    assert out[1, 0] == pytest.approx(s**2 + (a + b) ** 2)
    assert out[0, 2] == pytest.approx(g[0, 2])  # the same face: unchanged
