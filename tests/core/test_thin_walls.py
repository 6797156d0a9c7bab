"""Thin walls: the operator keeps the two faces of a wall apart (issue 12).

A washer and a plate 3 sample spacings thick, 20k area-uniform points on their
exact meshes (synthetic.cad_meshes), scaled to unit area.  Reference: the
intrinsic-Delaunay cotan FEM of the same mesh refined to edges of 0.012
(converged to about 0.2 %: bench/accuracy.py prints the two-level difference).
Before the same-sheet neighbourhoods the washer's area came out 0.57 and the
plate's 0.84, with mean eigenvalue errors of 29 % and 24 %.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

pytest.importorskip("manifold3d")
pytest.importorskip("robust_laplacian")

import hks
from hks.laplacian import MIN_WALL_SPACINGS
from synthetic import cad_meshes as cm
from synthetic.scans import random_rotation

N = 20_000
N_EIG = 10


def _part(build: Callable[[float], cm.Mesh], spacings: float, n: int) -> cm.Mesh:
    mesh, _ = cm.scaled_to_unit_area(build(cm.wall_for_spacings(build, spacings, n)))
    return mesh


def _sample(mesh: cm.Mesh, n: int, seed: int) -> np.ndarray:
    pts, _ = cm.sample_on_mesh(mesh, n, seed=seed)
    return pts @ random_rotation(seed).T


@pytest.fixture(scope="module", params=["washer", "plate"])
def thick3(request: pytest.FixtureRequest) -> tuple[str, np.ndarray, hks.AnalysisResult]:
    build = {"washer": cm.washer, "plate": cm.plate_with_holes}[request.param]
    mesh = _part(build, 3.0, N)
    ref = cm.fem_eigenvalues(cm.refine_to_length(mesh, 0.012), N_EIG)
    return request.param, ref, hks.analyze_points(_sample(mesh, N, seed=3))


def test_area_of_a_wall_three_spacings_thick(
    thick3: tuple[str, np.ndarray, hks.AnalysisResult],
) -> None:
    name, _, res = thick3
    assert abs(res.diagnostics["area"] - 1.0) <= 0.02, (name, res.diagnostics["area"])


def test_first_eigenvalues_of_a_wall_three_spacings_thick(
    thick3: tuple[str, np.ndarray, hks.AnalysisResult],
) -> None:
    name, ref, res = thick3
    vals = res.eigenvalues[res.eigenvalues > 0][:N_EIG]
    rel = np.abs(vals - ref) / ref
    assert rel.mean() <= 0.04, (name, np.round(rel, 3))
    # no thin-wall warning: 3 spacings is resolved
    assert not any("thin walls" in w for w in res.diagnostics["warnings"]), name


def test_a_cloud_too_coarse_for_its_wall_says_so_with_numbers() -> None:
    wall = 0.9 / math.sqrt(12_000)  # 0.9 spacings at 12k points
    mesh, _ = cm.scaled_to_unit_area(cm.washer(cm.wall_for_spacings(cm.washer, 0.9, 12_000)))
    true_wall = cm.wall_thickness(mesh)
    assert true_wall == pytest.approx(wall, rel=0.1)
    op = hks.estimate_operator(_sample(mesh, 12_000, seed=5))
    assert op.wall_thickness < MIN_WALL_SPACINGS * op.spacing
    assert op.wall_thickness == pytest.approx(true_wall, rel=0.35)
    (warning,) = [w for w in op.warnings if w.startswith("thin walls")]
    assert f"{op.wall_thickness:.3g}" in warning  # the thickness found
    assert f"{op.wall_thickness / MIN_WALL_SPACINGS:.3g}" in warning  # the spacing needed
    # the pipeline's diagnostics carry it too, beside the eps < rho/16 verdict
    res = hks.analyze_points(_sample(mesh, 12_000, seed=5))
    assert res.diagnostics["walls"]["thickness"] == pytest.approx(op.wall_thickness)
    assert res.diagnostics["walls"]["spacing_needed"] == pytest.approx(
        op.wall_thickness / MIN_WALL_SPACINGS
    )
    assert any(w.startswith("thin walls") for w in res.diagnostics["warnings"])


def test_a_thick_part_gets_no_thin_wall_diagnostic() -> None:
    mesh, _ = cm.scaled_to_unit_area(cm.filleted_box(0.08))
    op = hks.estimate_operator(_sample(mesh, 8_000, seed=2))
    assert not any(w.startswith("thin walls") for w in op.warnings)
    assert op.wall_thickness >= MIN_WALL_SPACINGS * op.spacing
