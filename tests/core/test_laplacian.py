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
