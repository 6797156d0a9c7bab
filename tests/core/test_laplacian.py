"""Invariants of the point-cloud Laplacians (docs/architecture.md, "SPCL: the weak form")."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import sparse

from hks import (
    DegenerateGeometryError,
    HKSError,
    TooFewPointsError,
    estimate_operator,
    point_cloud_laplacian,
)
from hks.laplacian import resolve_time
from synthetic import shapes


@pytest.fixture(scope="module")
def sphere_3k() -> np.ndarray:
    return shapes.sphere(3000, seed=1)


def test_spcl_is_a_true_laplacian(sphere_3k):
    L, M = point_cloud_laplacian(sphere_3k, method="spcl")
    L = sparse.csr_matrix(L)
    # symmetric bit for bit
    assert (L != L.T).nnz == 0
    off = L - sparse.diags(L.diagonal())
    assert off.data.max() <= 0.0
    row_sums = np.asarray(L.sum(axis=1)).ravel()
    assert np.abs(row_sums).max() <= 1e-12 * L.diagonal().max()
    # positive semi-definite: the smallest eigenvalue of M^-1/2 L M^-1/2 >= -tiny
    m = M.diagonal()
    assert np.all(m > 0)
    S = sparse.diags(m**-0.5) @ L @ sparse.diags(m**-0.5)
    lo = sparse.linalg.eigsh(S, k=1, sigma=-1.0, which="LM", return_eigenvectors=False)
    assert lo[0] >= -1e-8


def test_pcl_is_asymmetric_with_zero_row_sums(sphere_3k):
    L, M = point_cloud_laplacian(sphere_3k, method="pcl")
    assert abs(L - L.T).max() > 1e-3 * abs(L).max()
    row_sums = np.asarray(L.sum(axis=1)).ravel()
    assert np.abs(row_sums).max() <= 1e-10 * L.diagonal().max()
    assert np.allclose(M.diagonal(), 1.0)


def test_spcl_average_breaks_zero_row_sums(sphere_3k):
    # the literal average keeps the PCL's diagonal: rows no longer sum to zero,
    # which is why it is kept for comparison only (docs/architecture.md, "SPCL: the weak form")
    L, _ = point_cloud_laplacian(sphere_3k, method="spcl_average")
    assert abs(L - L.T).max() == 0.0
    row_sums = np.asarray(L.sum(axis=1)).ravel()
    assert np.abs(row_sums).max() > 1e-3 * L.diagonal().mean()


def test_robust_reference_available(sphere_3k):
    L, M = point_cloud_laplacian(sphere_3k, method="robust")
    assert L.shape == (3000, 3000)
    assert abs(M.diagonal().sum() / (4 * np.pi) - 1) < 0.05


@pytest.mark.parametrize(
    ("points", "area"),
    [
        (shapes.sphere(20000, seed=2), 4 * np.pi),
        (shapes.cube(20000, edge=2.0, seed=3), 24.0),
    ],
    ids=["sphere", "cube-edge-2"],
)
def test_total_mass_is_surface_area(points, area):
    op = estimate_operator(points)
    assert abs(op.total_area / area - 1) < 0.02


def test_areas_recover_star_beyond_first_neighbours():
    # with 12 neighbours a plain local Delaunay misses ~16 % of the sphere's area;
    # growing uncertain stars must recover it
    op = estimate_operator(shapes.sphere(5000, seed=4), n_neighbors=12)
    assert abs(op.total_area / (4 * np.pi) - 1) < 0.005


def test_time_rules():
    eps = 0.01
    assert resolve_time(eps, t=None, t_factor=2.0, t_rule="factor") == pytest.approx(2e-4)
    assert resolve_time(eps, t=None, t_factor=2.0, t_rule="theory") == pytest.approx(eps**0.4)
    assert resolve_time(eps, t=3e-3, t_factor=2.0, t_rule="absolute") == 3e-3
    with pytest.raises(HKSError):
        resolve_time(eps, t=None, t_factor=1.0, t_rule="absolute")


def test_absolute_t_is_used(sphere_3k):
    op = estimate_operator(sphere_3k, t=0.01)
    assert op.t == 0.01
    assert op.spacing == pytest.approx(np.sqrt(4 * np.pi / 3000), rel=0.02)


def test_too_large_t_is_a_clear_error(sphere_3k):
    with pytest.raises(HKSError, match="too large"):
        estimate_operator(sphere_3k, t=10.0)


@pytest.mark.parametrize(
    ("points", "error"),
    [
        (np.zeros((10, 3)), TooFewPointsError),
        (np.repeat([[1.0, 2.0, 3.0]], 100, axis=0), DegenerateGeometryError),
        (np.outer(np.linspace(0, 1, 200), [1.0, 2.0, 3.0]), DegenerateGeometryError),
        (np.full((100, 3), np.nan), HKSError),
        (np.zeros((100, 2)), HKSError),
    ],
    ids=["too-few", "identical", "collinear", "nan", "2d"],
)
def test_degenerate_input_gives_typed_error(points, error):
    with pytest.raises(error):
        estimate_operator(points)


def test_unknown_method():
    with pytest.raises(HKSError, match="unknown method"):
        estimate_operator(shapes.sphere(100), method="cotan")  # type: ignore[arg-type]


def test_operator_does_not_depend_on_the_query_threads():
    # KD-tree queries take numba's thread count (hks.neighbors.query_workers)
    # instead of one thread a core: the neighbours, hence the operator, are the
    # same with one thread and with two
    import numba

    from hks.neighbors import query_workers

    pts = shapes.sphere(3000, seed=21)
    before = numba.get_num_threads()
    ops = []
    try:
        for threads in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            numba.set_num_threads(threads)
            assert query_workers() == threads
            ops.append(estimate_operator(pts))
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(ops[0].L.data, ops[1].L.data)
    np.testing.assert_array_equal(ops[0].L.indices, ops[1].L.indices)
    np.testing.assert_array_equal(ops[0].areas, ops[1].areas)


def _radius_graph_by_coo(points, radius, tree, k_guess):
    # the former build of hks.neighbors.radius_graph (COO of every pass, summed)
    n = points.shape[0]
    rows_left, k = np.arange(n), max(int(k_guess), 8)
    rows, cols, d2 = [], [], []
    while rows_left.size:
        kk = min(k + 1, n)
        d, j = tree.query(points[rows_left], k=kk, distance_upper_bound=radius)
        full = np.isfinite(d[:, -1]) & (kk < n)
        dd, jj = d[~full], j[~full]
        rr = np.repeat(rows_left[~full], kk)
        keep = np.isfinite(dd.ravel())
        rr, cc, dv = rr[keep], jj.ravel()[keep], dd.ravel()[keep]
        rows.append(rr[rr != cc])
        cols.append(cc[rr != cc])
        d2.append(dv[rr != cc] ** 2)
        rows_left, k = rows_left[full], 2 * k
    g = sparse.csr_matrix(
        (np.concatenate(d2), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )
    g.sort_indices()
    return g


@pytest.mark.parametrize("k_guess", [8, 64], ids=["several passes", "one pass"])
def test_radius_graph_is_the_coo_build_bit_for_bit(k_guess):
    from hks.neighbors import build_tree, radius_graph

    pts = shapes.sphere(2000, seed=2)
    pts[1] = pts[0]  # a duplicate: its zero distance stays an explicit entry
    tree = build_tree(pts)
    new, old = (
        radius_graph(pts, 0.15, tree=tree, k_guess=k_guess),
        _radius_graph_by_coo(pts, 0.15, tree, k_guess),
    )
    assert new.has_sorted_indices
    assert new.indices.dtype == old.indices.dtype
    np.testing.assert_array_equal(new.indptr, old.indptr)
    np.testing.assert_array_equal(new.indices, old.indices)
    np.testing.assert_array_equal(new.data, old.data)
    assert (new.data == 0).sum() == 2


def test_moment_scale_is_the_numpy_formula_bit_for_bit():
    # hks.laplacian._moment_scale's compiled loops against the NumPy form
    # they replaced, with rows of both kinds (lifted: 3-D distances)
    from hks.laplacian import _moment_scale
    from hks.neighbors import local_frames, radius_graph

    rng = np.random.default_rng(0)
    pts = shapes.sphere(3000, seed=3) * 7.3 + 1.1
    normals = local_frames(pts, 24).normals
    d2 = radius_graph(pts, 0.85, k_guess=64)
    rows = np.repeat(np.arange(pts.shape[0]), np.diff(d2.indptr))
    mass = rng.random(d2.nnz) * 1e3
    lift = rng.random(pts.shape[0]) < 0.2
    # the former np.einsum("ij,ij->i", diff, normals[rows]), in the order NumPy
    # 2.4 adds the three products (equal bit for bit here; spelled out so that
    # the test does not depend on einsum's loop)
    diff, nr = pts[d2.indices] - pts[rows], normals[rows]
    offset = (diff[:, 0] * nr[:, 0] + diff[:, 2] * nr[:, 2]) + diff[:, 1] * nr[:, 1]
    tangential2 = np.where(lift[rows], d2.data, d2.data - offset**2)
    m2 = np.bincount(rows, weights=mass * tangential2, minlength=pts.shape[0])
    s = 4.0 / np.where(m2 > 0, m2, np.inf)
    s[~np.isfinite(s) | (s == 0)] = 1.0
    np.testing.assert_array_equal(
        _moment_scale(pts, normals, d2, mass, lift), 0.5 * (s[rows] + s[d2.indices])
    )
