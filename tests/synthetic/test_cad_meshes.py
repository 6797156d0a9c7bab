"""synthetic.cad_meshes: the filleted boxes are the convex surfaces they stand for.

The bench (bench/accuracy.py) takes a mesh's own area as the truth.
manifold3d's ``batch_hull`` folded the r = 0.18 box over itself near an
edge (5 inverted faces, 2.2 % more area than the rounded box), which the
bench then reported as the operator's area defect (0.978); the hull is now
qhull's, oriented outwards.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("manifold3d")

from synthetic import cad_meshes as cm


@pytest.mark.parametrize("radius", [0.02, 0.08, 0.18])
def test_filleted_box_is_convex_outward_closed_with_the_rounded_area(radius: float) -> None:
    size = (1.0, 0.6, 0.4)
    mesh = cm.filleted_box(radius, size)
    v = mesh.vertices[mesh.faces]
    normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    # outward, every face (a fold turns some inward)
    outward = np.einsum("ij,ij->i", normal, v.mean(axis=1) - mesh.vertices.mean(axis=0))
    assert (outward > 0).all()
    edges = np.sort(
        np.concatenate([mesh.faces[:, [0, 1]], mesh.faces[:, [1, 2]], mesh.faces[:, [2, 0]]]),
        axis=1,
    )
    _, count = np.unique(edges, axis=0, return_counts=True)
    assert (count == 2).all()
    # flat faces, 12 quarter cylinders, 8 eighths of a sphere; the facets are
    # inscribed, a little short (measured 0.9996-0.9997; before: r=0.18 1.0216)
    a, b, c = (s - 2 * radius for s in size)
    exact = 2 * (a * b + b * c + c * a) + 2 * math.pi * radius * (a + b + c)
    exact += 4 * math.pi * radius**2
    assert mesh.area / exact == pytest.approx(1.0, abs=1e-3)
