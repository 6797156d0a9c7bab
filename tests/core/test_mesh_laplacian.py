"""The mesh Laplacian against robust-laplacian's, and a mesh against a scan of its part."""

from __future__ import annotations

import numpy as np
import pytest
import robust_laplacian
from mesh_parts import box_mesh, box_samples, relative_errors
from scipy import sparse
from scipy.spatial import ConvexHull

from hks import AnalysisParams, TriangleMesh, analyze_mesh, analyze_points, mesh_laplacian
from hks.descriptors import descriptor_distance, descriptor_of


def hemisphere_with_slivers_and_fins() -> tuple[np.ndarray, np.ndarray]:
    """An open, flattened hemisphere (long thin triangles), with three fins on one edge."""
    rng = np.random.default_rng(0)
    p = rng.standard_normal((400, 3))
    p /= np.linalg.norm(p, axis=1)[:, None]
    f = ConvexHull(p).simplices
    f = f[p[f].mean(axis=1)[:, 2] > 0]
    used, inv = np.unique(f, return_inverse=True)
    v, f = p[used].copy(), inv.reshape(-1, 3)
    v[:, 2] *= 0.01  # slivers: the flattened triangles have angles near pi
    a, b = f[0, 0], f[0, 1]
    n = v.shape[0]
    v = np.vstack([v, [[0, 0, 0.5], [0.3, 0.2, 0.6], [0.1, -0.3, 0.4]]])
    fins = [[a, b, n], [b, a, n + 1], [a, b, n + 2]]  # edge ab: 4 faces, non-manifold
    return v, np.vstack([f, fins])


def test_matches_robust_laplacian_on_slivers_and_a_nonmanifold_edge():
    v, f = hemisphere_with_slivers_and_fins()
    L, M = mesh_laplacian(v, f)
    L_ref, M_ref = robust_laplacian.mesh_laplacian(v, f)
    scale = abs(L_ref).max()
    assert abs(L - L_ref).max() < 1e-10 * scale
    np.testing.assert_allclose(M.diagonal(), M_ref.diagonal(), rtol=1e-10, atol=0)
    # a Laplacian: symmetric, zero rows, non-negative weights (intrinsic Delaunay)
    assert abs(L - L.T).max() == 0
    assert abs(np.asarray(L.sum(axis=1))).max() < 1e-12 * scale
    off = L - sparse.diags(L.diagonal())
    assert off.max() <= 0
    # whereas the plain cotan Laplacian of these slivers has positive off-diagonals
    assert _plain_cotan_max_offdiag(v, f) > 0


def _plain_cotan_max_offdiag(v: np.ndarray, f: np.ndarray) -> float:
    w = []
    for i in range(3):
        a, b, c = v[f[:, i]], v[f[:, (i + 1) % 3]], v[f[:, (i + 2) % 3]]
        u, t = b - a, c - a
        w.append(-0.5 * np.einsum("ij,ij->i", u, t) / np.linalg.norm(np.cross(u, t), axis=1))
    return float(max(x.max() for x in w))


def test_box_mesh_spectrum_converges_and_matches_a_scan_of_the_part():
    v, f = box_mesh()
    coarse = analyze_mesh(TriangleMesh(v, f), AnalysisParams(n_eigenpairs=40))
    fine = analyze_mesh(TriangleMesh(v, f), AnalysisParams(n_eigenpairs=40, mesh_vertices=60000))
    d = coarse.diagnostics
    assert d["source"] == "mesh" and d["mesh"]["n_faces_input"] == 12
    assert d["area"] == pytest.approx(2 * (0.6 + 0.4 + 0.24), rel=1e-9)  # exact, edges and all
    assert d["components"] == 1
    assert 10000 <= coarse.cloud.points.shape[0] <= 40000
    # refinement has converged: 20k-vertex target vs 60k within 0.5 %
    assert relative_errors(coarse.eigenvalues, fine.eigenvalues).mean() < 0.005
    # the target for a cloud of 20k points: mean error of the 30 smallest <= 4 %
    scan = analyze_points(box_samples(20000, seed=1), AnalysisParams(n_eigenpairs=40))
    err = relative_errors(scan.eigenvalues, fine.eigenvalues)
    assert err.mean() <= 0.04, err
    # the signature is intrinsic and area-weighted, so the mesh's global descriptor
    # finds the scan of its part closer than a scan of a thinner box
    other = analyze_points(box_samples(20000, seed=3, dz=0.25), AnalysisParams(n_eigenpairs=40))
    d_mesh, d_scan, d_other = (descriptor_of(r) for r in (coarse, scan, other))
    same = descriptor_distance(d_mesh, d_scan)
    assert same < descriptor_distance(d_mesh, d_other)
    assert same < descriptor_distance(d_scan, d_other)
