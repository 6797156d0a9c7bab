"""hks.normals: oriented normals point out of closed parts and open views alike."""

from __future__ import annotations

import numpy as np

from hks.normals import oriented_normals
from synthetic import parts, shapes


def test_oriented_normals_point_outwards_and_are_deterministic() -> None:
    part = parts.union_of_cubes(8000, fillet_radius=0.1, seed=1)
    n = oriented_normals(part.points)
    assert np.mean(np.einsum("ij,ij->i", n, part.normals) > 0) == 1.0
    assert np.array_equal(n, oriented_normals(part.points))
    # an open single-view patch (the front of a sphere) points out too
    s = shapes.sphere(4000, seed=3)
    cap = s[s[:, 0] > 0.2]
    assert np.mean(np.einsum("ij,ij->i", oriented_normals(cap), cap) > 0) == 1.0
