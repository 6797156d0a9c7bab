"""Spectrum of the SPCL against the unit sphere's l(l+1) and other ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import sparse

from hks import AnalysisParams, analyze_points, estimate_operator, laplacian_spectrum
from hks.reduced_basis import partition_of_unity_basis, reduced_basis_centres
from synthetic import shapes
from synthetic.shapes import SPHERE_EIGENVALUES

FIRST_24 = SPHERE_EIGENVALUES[1:25]  # l = 1..4


def _errors(eigenvalues: np.ndarray) -> np.ndarray:
    nonzero = eigenvalues[eigenvalues > 0][:24]
    return np.abs(nonzero - FIRST_24) / FIRST_24


@pytest.mark.parametrize(
    "n", [20000, pytest.param(100000, marks=pytest.mark.slow)], ids=["20k", "100k"]
)
def test_sphere_eigenvalues(sphere_analysis, n):
    res = sphere_analysis(n)
    err = _errors(res.eigenvalues)
    assert err.size == 24
    assert err.mean() < 0.01, f"mean error {err.mean():.4f}"
    assert err.max() < 0.02, f"max error {err.max():.4f}"
    assert res.diagnostics["components"] == 1
    assert res.eigenvalues[0] == 0.0


def test_eigenvectors_are_m_orthonormal(sphere_analysis):
    res = sphere_analysis(20000)
    phi, m = res.eigenvectors, res.mass
    gram = phi.T @ (phi * m[:, None])
    assert np.abs(gram - np.eye(gram.shape[0])).max() < 1e-8


def test_exact_solver_residuals_and_signs():
    op = estimate_operator(shapes.sphere(3000, seed=5))
    spec = laplacian_spectrum(op.L, op.M, n_eigenpairs=40, seed=0)
    assert spec.diagnostics.max_residual < 1e-8
    assert spec.diagnostics.solver == "cholmod"
    # sign convention: the largest-magnitude entry of every eigenvector is positive
    phi = spec.eigenvectors
    assert np.all(phi[np.argmax(np.abs(phi), axis=0), np.arange(phi.shape[1])] > 0)
    assert spec.diagnostics.total_mass == pytest.approx(op.total_area)


@pytest.mark.parametrize("solver", ["superlu", "lobpcg"])
def test_fallback_solvers_agree_with_cholmod(solver):
    op = estimate_operator(shapes.sphere(1500, seed=6))
    ref = laplacian_spectrum(op.L, op.M, n_eigenpairs=16, solver="cholmod")
    alt = laplacian_spectrum(op.L, op.M, n_eigenpairs=16, solver=solver)
    assert alt.diagnostics.solver == solver
    np.testing.assert_allclose(alt.eigenvalues[1:], ref.eigenvalues[1:], rtol=1e-6)


def test_reduced_basis_close_to_exact():
    pts = shapes.sphere(8000, seed=7)
    op = estimate_operator(pts)
    exact = laplacian_spectrum(op.L, op.M, n_eigenpairs=30)
    U = partition_of_unity_basis(pts, op.areas, n_centres=600)
    red = laplacian_spectrum(op.L, op.M, n_eigenpairs=30, basis=U)
    # Ritz values are upper bounds of the operator's eigenvalues
    assert np.all(red.eigenvalues[1:] >= exact.eigenvalues[1:] * (1 - 1e-9))
    rel = (red.eigenvalues[1:25] - exact.eigenvalues[1:25]) / exact.eigenvalues[1:25]
    assert rel.max() < 0.01
    gram = red.eigenvectors.T @ (red.eigenvectors * red.mass[:, None])
    assert np.abs(gram - np.eye(30)).max() < 1e-8
    assert red.diagnostics.solver.startswith("reduced[1800]")


def test_a_large_walled_cloud_gets_more_centres():
    # one per 33 points where the operator found a wall (issue #12: walls 2
    # spacings thick at 100k points), the usual 10 per eigenpair elsewhere
    assert reduced_basis_centres(100_000, 100, walled=True) == 3030
    assert reduced_basis_centres(100_000, 100) == 1000
    # at most 40 per eigenpair (a million points)
    assert reduced_basis_centres(1_000_000, 100, walled=True) == 4000
    # below 33k points a walled cloud keeps the count (and results) it had
    assert reduced_basis_centres(20_000, 100, walled=True) == 1000
    assert reduced_basis_centres(20_000, 100) == 1000
    # an explicit count and the small-cloud rule ignore it
    assert reduced_basis_centres(100_000, 100, 1500, walled=True) == 1500
    assert reduced_basis_centres(5_000, 100, walled=True) == reduced_basis_centres(5_000, 100)


def test_two_disjoint_spheres_have_two_zero_eigenvalues():
    a = shapes.sphere(2000, seed=8)
    b = shapes.sphere(2000, seed=9) + np.array([5.0, 0.0, 0.0])
    res = analyze_points(np.vstack([a, b]), AnalysisParams(n_eigenpairs=20))
    assert res.diagnostics["components"] == 2
    assert np.count_nonzero(res.eigenvalues == 0.0) == 2
    assert res.eigenvalues[2] > 0.5
    assert any("2 near-zero eigenvalues" in w for w in res.diagnostics["warnings"])


def test_scaling_scales_eigenvalues():
    pts = shapes.sphere(3000, seed=10)
    base = analyze_points(pts, AnalysisParams(n_eigenpairs=30))
    s = 7.5
    scaled = analyze_points(pts * s, AnalysisParams(n_eigenpairs=30))
    np.testing.assert_allclose(scaled.eigenvalues[1:] * s**2, base.eigenvalues[1:], rtol=1e-7)


def test_identity_mass_and_bad_mass():
    L = sparse.csr_matrix(
        np.array([[1.0, -1.0, 0, 0], [-1.0, 2.0, -1.0, 0], [0, -1.0, 2.0, -1.0], [0, 0, -1.0, 1.0]])
    )
    spec = laplacian_spectrum(L, None, n_eigenpairs=2)
    path = 2 - 2 * np.cos(np.pi * np.arange(4) / 4)  # path graph eigenvalues
    np.testing.assert_allclose(spec.eigenvalues, path[:2], atol=1e-12)
    with pytest.raises(Exception, match="mass"):
        laplacian_spectrum(L, sparse.diags([1.0, 0.0, 1.0, 1.0]), n_eigenpairs=2)


def test_operator_solve_is_the_pipelines_bit_for_bit():
    # the README's laplacian_spectrum(op) is the path analyze_points takes (the
    # reduced basis here: 2000 points, 20 eigenpairs -> 200 centres)
    res = analyze_points(shapes.sphere(2000, seed=11), AnalysisParams(n_eigenpairs=20))
    spec = laplacian_spectrum(res.operator, n_eigenpairs=20, seed=0)
    assert spec.diagnostics.solver == res.diagnostics["solver"]
    assert spec.diagnostics.solver.startswith("reduced[600]")
    np.testing.assert_array_equal(spec.eigenvalues, res.eigenvalues)
    np.testing.assert_array_equal(spec.eigenvectors, res.eigenvectors)


def test_operator_solve_does_not_depend_on_the_callers_blas_threads():
    from threadpoolctl import threadpool_limits

    op = estimate_operator(shapes.sphere(3000, seed=12))
    runs = []
    for threads in (1, 2):
        with threadpool_limits(limits=threads, user_api="blas"):
            runs.append(laplacian_spectrum(op, n_eigenpairs=40, seed=0, basis=None))
    np.testing.assert_array_equal(runs[0].eigenvalues, runs[1].eigenvalues)
    np.testing.assert_array_equal(runs[0].eigenvectors, runs[1].eigenvectors)


def test_an_unsound_reduced_basis_falls_back_to_the_exact_solve():
    # 150 centres x 3 functions on 400 points: the basis is rank deficient, the
    # reduced pencil singular; the answer must be the exact solve, with a warning
    op = estimate_operator(shapes.sphere(400, seed=3))
    spec = laplacian_spectrum(op, n_eigenpairs=20, n_centres=150)
    exact = laplacian_spectrum(op, n_eigenpairs=20, basis=None)
    assert spec.diagnostics.solver == "cholmod"
    assert any("reduced-basis eigensolve" in w for w in spec.diagnostics.warnings)
    np.testing.assert_array_equal(spec.eigenvalues, exact.eigenvalues)
    assert spec.diagnostics.max_residual < 1e-8


def test_bare_b_product_gives_arpack_the_same_bits():
    # the reduced solve hands ARPACK x -> B x as a bare operator
    # (hks.spectrum._bare_product, CSR arrays of the symmetric B) instead of B:
    # the product and the eigenpairs must not change by a bit
    import scipy.sparse.linalg as sla

    from hks.spectrum import _bare_product, _shift_invert_operator, _symmetric_part

    rng = np.random.default_rng(5)
    R = sparse.random(300, 300, density=0.03, random_state=rng, format="csr")
    B = _symmetric_part(sparse.csr_matrix(R @ R.T + sparse.identity(300)))
    A = _symmetric_part(sparse.csr_matrix(sparse.diags(rng.random(300) + 1.0) + R + R.T))
    A = _symmetric_part(sparse.csr_matrix(A @ A.T))
    x = rng.standard_normal(300)
    np.testing.assert_array_equal(_bare_product(B).matvec(x), B @ x)
    sigma = -1e-3
    opinv = _shift_invert_operator((A - sigma * B).tocsc(), "superlu", reduced=True)
    v0 = rng.standard_normal(300)
    runs = [
        sla.eigsh(A, k=10, M=M, sigma=sigma, OPinv=opinv, v0=v0, tol=1e-10)
        for M in (B, _bare_product(B))
    ]
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
