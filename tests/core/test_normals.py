"""hks.normals: oriented normals point out of closed parts and open views alike."""

from __future__ import annotations

import numpy as np
import pytest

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


@pytest.mark.parametrize("relative", [True, False], ids=["relative to centres", "absolute"])
def test_neighborhood_pca_is_the_numpy_form_bit_for_bit(relative: bool) -> None:
    # hks.neighbors._covariances (compiled) against the NumPy form it replaced:
    # the same covariances, hence the same frames, bit for bit; on neighbour
    # lists sliced from wider ones (int32 and int64), as the sheet tests pass them
    from scipy.spatial import cKDTree

    from hks.neighbors import neighborhood_pca

    rng = np.random.default_rng(4)
    pts = shapes.cube(3000, seed=5) * 3.1 + 0.7 + rng.normal(scale=1e-3, size=(3000, 3))
    idx = cKDTree(pts).query(pts, k=25)[1][:, 1:]
    for nb in (idx, idx[:, :8], idx.astype(np.int32)[:, :12]):
        nbh = pts[nb] - pts[:, None, :] if relative else pts[nb]
        centred = nbh - nbh.mean(axis=1, keepdims=True)
        cov = np.einsum("nki,nkj->nij", centred, centred) / nb.shape[1]
        w_ref, v_ref = np.linalg.eigh(cov)
        w, v = neighborhood_pca(pts, nb, relative_to=pts if relative else None)
        np.testing.assert_array_equal(w, w_ref)
        np.testing.assert_array_equal(v, v_ref)
