"""Eigenpairs of ``L phi = lambda M phi`` for a point-cloud Laplacian.

The solver is shift-invert Lanczos (ARPACK through ``scipy.sparse.linalg.eigsh``)
on the symmetric standard form ``S = M^-1/2 L M^-1/2`` (M is diagonal), with a
shift slightly below zero so that ``L - sigma M`` is positive definite and can be
factored by a sparse Cholesky (CHOLMOD) — much faster than SuperLU on these
wide-stencil matrices.  Fallbacks, each tested: SuperLU shift-invert when
CHOLMOD is unavailable or the matrix is not numerically PD, then LOBPCG.

Determinism: the Lanczos start vector comes from a seeded generator, each
eigenvector's sign is fixed so that its largest-magnitude entry is positive, and
the whole solve runs with one BLAS thread (:mod:`hks.determinism`): ARPACK's
reorthogonalisation and CHOLMOD's supernodal solves are BLAS calls whose last
bits depend on the thread count, so without the pin ``laplacian_spectrum(op)``
called directly (the README's form) could differ from the worker's result.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from scipy import sparse
from scipy.sparse import linalg as sla

from .determinism import deterministic_blas
from .errors import HKSError, SolverError
from .laplacian import LaplacianOperator
from .reduced_basis import (
    operator_basis,
    reduced_basis_centres,
    reduced_basis_support,
)

try:  # CHOLMOD is optional at import time; the fallback is SuperLU
    from sksparse.cholmod import CholmodError, CholmodNotPositiveDefiniteError
    from sksparse.cholmod import cholesky as _cholmod_cholesky

    HAVE_CHOLMOD = True
except ImportError:  # pragma: no cover - exercised only without scikit-sparse
    HAVE_CHOLMOD = False

ZERO_TOL = 1e-6  # relative to lambda_max of the computed set: "near-zero" eigenvalue


@dataclass(frozen=True)
class SpectrumDiagnostics:
    """Checks of a computed spectrum, reported with every job.

    Attributes
    ----------
    max_residual : float
        max_i ||A x_i - lambda_i B x_i|| / (max(lambda_i, 1) ||B x_i||) of the problem
        solved (the reduced one when a basis is used).
    full_residual : float
        The same against the full operator (equals max_residual without a basis).
    n_zero : int
        Eigenvalues within ``ZERO_TOL * lambda_k`` of zero: one per connected component.
    total_mass : float
        Trace of M (the estimated surface area).
    solver : str
        Which solver produced the result.
    seconds : float
    warnings : list of str
    """

    max_residual: float
    n_zero: int
    total_mass: float
    solver: str
    seconds: float
    min_eigenvalue: float
    full_residual: float = 0.0
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "max_residual": self.max_residual,
            "n_zero_eigenvalues": self.n_zero,
            "total_mass": self.total_mass,
            "solver": self.solver,
            "seconds": self.seconds,
            "min_eigenvalue": self.min_eigenvalue,
            "full_residual": self.full_residual,
            "warnings": list(self.warnings),
        }


@dataclass(frozen=True)
class Spectrum:
    """The k smallest eigenpairs.

    Attributes
    ----------
    eigenvalues : ndarray of shape (k,)
        Ascending, the near-zero ones clipped to exactly 0.
    eigenvectors : ndarray of shape (n, k)
        M-orthonormal: ``phi.T @ M @ phi = I``.
    mass : ndarray of shape (n,)
        Diagonal of M.
    diagnostics : SpectrumDiagnostics
    """

    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    mass: np.ndarray
    diagnostics: SpectrumDiagnostics


def laplacian_spectrum(
    L: LaplacianOperator | sparse.spmatrix,
    M: sparse.spmatrix | None = None,
    *,
    n_eigenpairs: int = 100,
    seed: int = 0,
    solver: str = "auto",
    tol: float | None = None,
    basis: sparse.spmatrix | Literal["auto"] | None = "auto",
    n_centres: int | None = None,
) -> Spectrum:
    """Smallest ``n_eigenpairs`` eigenpairs of ``L phi = lambda M phi``.

    Parameters
    ----------
    L : LaplacianOperator, or sparse matrix of shape (n, n)
        The operator of :func:`hks.point_cloud_laplacian` (or
        :func:`hks.estimate_operator`, or a mesh's): then ``M`` comes from it and,
        for large clouds, the solve is the pipeline's fast one, in the reduced
        basis built on its points (see ``basis``).  Or a bare symmetric
        positive semi-definite matrix, solved exactly.
    M : sparse diagonal matrix of shape (n, n), optional
        Mass matrix; identity if omitted.  Not with an operator.
    n_eigenpairs : int
        Number of eigenpairs k (capped below the problem size).
    seed : int
        Seeds the Lanczos start vector.
    solver : {"auto", "cholmod", "superlu", "lobpcg"}
        ``"auto"`` tries CHOLMOD, then SuperLU, then LOBPCG.
    tol : float, optional
        ARPACK relative tolerance (0 = machine precision).  Default: machine
        precision for the exact solve, ``REDUCED_TOL`` for a reduced one (see there).
    basis : "auto", sparse matrix of shape (n, r), or None
        A matrix: solve in the span of its columns (Rayleigh-Ritz): eigenpairs of
        ``U^T L U y = lambda U^T M U y``, returned as ``phi = U y``.  See
        :mod:`hks.reduced_basis`.  The residuals in the diagnostics are then those
        of the reduced problem; ``full_residual`` measures the approximation.
        ``"auto"`` (default): for an operator that carries its points, the
        partition-of-unity basis the pipeline uses when the cloud is large enough
        (:func:`hks.reduced_basis.reduced_basis_centres`, supports
        :func:`hks.reduced_basis.reduced_basis_support`), else the exact solve;
        a reduced result that is not sane (:func:`spectrum_is_sane`) is replaced
        by the exact solve, with a warning.  This is exactly what
        :func:`hks.analyze_points` runs.  ``None``: always the exact solve.
    n_centres : int, optional
        With ``"auto"``: solve in a basis of this many centres, whatever the
        cloud's size (default: the pipeline's rule, 10 per eigenpair, more on a
        large cloud whose operator found a wall, fewer for a few thousand
        points, none below).

    BLAS runs single-threaded inside (:mod:`hks.determinism`): the same input
    gives the same bits whatever the machine's or the caller's thread settings.
    """
    with deterministic_blas():
        if isinstance(L, LaplacianOperator):
            if M is not None:
                raise HKSError("pass either an operator or (L, M), not both")
            if isinstance(basis, str) and basis == "auto":
                return _auto_spectrum(L, n_eigenpairs, seed, solver, tol, n_centres)
            L, M = L.L, L.M
        return _spectrum(L, M, n_eigenpairs, seed, solver, tol, basis)


def _auto_spectrum(
    op: LaplacianOperator,
    n_eigenpairs: int,
    seed: int,
    solver: str,
    tol: float | None,
    n_centres: int | None,
) -> Spectrum:
    """The pipeline's solve of ``op``: the reduced basis where the rule gives one,
    the exact solve when it does not or when the reduced result is not sane."""
    t0 = time.perf_counter()
    basis = _auto_basis(op, n_eigenpairs, n_centres)
    if basis is None:
        return _spectrum(op.L, op.M, n_eigenpairs, seed, solver, tol, None)
    # a reduced problem that is not positive definite (basis functions on too
    # few points) gives garbage or no result: then solve the full one
    try:
        spec = _spectrum(op.L, op.M, n_eigenpairs, seed, solver, tol, basis)
    except SolverError as exc:
        note = f"the reduced-basis eigensolve failed ({exc}): solved the full problem instead"
    else:
        if spectrum_is_sane(spec):
            return spec
        note = (
            f"the reduced-basis eigensolve was not sane (min eigenvalue "
            f"{spec.diagnostics.min_eigenvalue:.3g}, residual "
            f"{spec.diagnostics.max_residual:.3g}): solved the full problem instead"
        )
    exact = _spectrum(op.L, op.M, n_eigenpairs, seed, solver, tol, None)
    diag = replace(
        exact.diagnostics,
        seconds=time.perf_counter() - t0,
        warnings=[note, *exact.diagnostics.warnings],
    )
    return replace(exact, diagnostics=diag)


def spectrum_is_sane(spec: Spectrum) -> bool:
    """Finite, non-negative (to the zero tolerance), small residuals."""
    vals = spec.eigenvalues
    lam_k = max(abs(float(vals[-1])), 1e-300) if vals.size else 1.0
    return bool(
        vals.size
        and np.all(np.isfinite(vals))
        and spec.diagnostics.min_eigenvalue >= -ZERO_TOL * lam_k
        and spec.diagnostics.max_residual <= 1e-6
    )


def _spectrum(
    L: sparse.spmatrix,
    M: sparse.spmatrix | None,
    n_eigenpairs: int,
    seed: int,
    solver: str,
    tol: float | None,
    basis: sparse.spmatrix | str | None,
) -> Spectrum:
    """Eigenpairs of the pencil (L, M), in the span of ``basis`` when it is a matrix."""
    t0 = time.perf_counter()
    if isinstance(basis, str):
        if basis != "auto":
            raise HKSError(f"unknown basis {basis!r}; use 'auto', None or a sparse matrix")
        basis = None  # a bare matrix has no geometry to build a basis on
    L = sparse.csr_matrix(L, dtype=np.float64)
    n = L.shape[0]
    if L.shape != (n, n):
        raise HKSError(f"L must be square, got {L.shape}")
    m = np.ones(n) if M is None else np.asarray(sparse.csr_matrix(M).diagonal(), dtype=np.float64)
    if np.any(~np.isfinite(m)) or np.any(m <= 0):
        raise HKSError("the mass matrix must be diagonal with positive entries")
    if np.any(~np.isfinite(L.data)):
        raise HKSError("L contains NaN or Inf")
    if solver not in _SOLVER_ORDER:
        raise HKSError(f"unknown solver {solver!r}; use one of {', '.join(_SOLVER_ORDER)}")
    Ut: sparse.csr_matrix | None = None  # the basis, transposed
    if basis is None:
        # symmetric standard form S = M^-1/2 L M^-1/2 (M is diagonal)
        dinv = 1.0 / np.sqrt(m)
        S = sparse.diags(dinv) @ L @ sparse.diags(dinv)
        S = ((S + S.T) * 0.5).tocsc()
        k = _cap_k(n_eigenpairs, n)
        vals, vecs, name, errors = _solve(S, None, k, seed, solver, 0.0 if tol is None else tol)
        phi = vecs * dinv[:, None]
    else:
        U = sparse.csr_matrix(basis, dtype=np.float64)
        if U.shape[0] != n:
            raise HKSError(f"basis has {U.shape[0]} rows, the operator {n}")
        Ut = U.T.tocsr()
        MU = sparse.csr_matrix(
            (U.data * np.repeat(m, np.diff(U.indptr)), U.indices, U.indptr), U.shape
        )
        Lr = _symmetric_part(Ut @ (L @ U))
        Mr = _symmetric_part(Ut @ MU)
        k = _cap_k(n_eigenpairs, U.shape[1])
        vals, y, name, errors = _solve(
            Lr,
            Mr,
            k,
            seed,
            solver,
            REDUCED_TOL if tol is None else tol,
            ncv=_reduced_lanczos_vectors(k, U.shape[1]),
        )
        name = f"reduced[{U.shape[1]}]+{name}"
        phi = U @ y
    idx = np.argsort(vals, kind="stable")
    vals = vals[idx]
    phi = np.ascontiguousarray(phi[:, idx])
    # M-orthonormalise (the solver's vectors are orthonormal to ~1e-12 already)
    norms = np.sqrt(np.einsum("ij,ij,i->j", phi, phi, m))
    phi /= norms
    _fix_signs(phi)
    L_phi = L @ phi
    M_phi = phi * m[:, None]
    full_res = _residuals(L_phi, M_phi, vals)
    # the reduced pencil's products, through the basis: U^T L phi = Lr y (L is
    # symmetric), at a third of the cost of Lr @ y and Mr @ y
    res = full_res if Ut is None else _residuals(Ut @ L_phi, Ut @ M_phi, vals)
    diag = _diagnostics(m, vals, phi, res, full_res, name, time.perf_counter() - t0, errors)
    vals = np.where(np.abs(vals) <= ZERO_TOL * max(abs(vals[-1]), 1e-300), 0.0, vals)
    return Spectrum(eigenvalues=vals, eigenvectors=phi, mass=m, diagnostics=diag)


def _auto_basis(
    op: LaplacianOperator, n_eigenpairs: int, n_centres: int | None
) -> sparse.csr_matrix | None:
    """The pipeline's reduced basis for ``op``, or None when the exact solve is used."""
    if op.points is None:
        return None
    m = n_centres or reduced_basis_centres(
        op.points.shape[0], n_eigenpairs, walled=op.sheet_graph is not None
    )
    if m is None:
        return None
    support = reduced_basis_support(m, n_eigenpairs)
    return operator_basis(op.points, op.areas, op.L, op.sheet_graph, n_centres=m, support=support)


_SOLVER_ORDER = {
    "auto": ["cholmod", "superlu", "lobpcg"],
    "cholmod": ["cholmod"],
    "superlu": ["superlu"],
    "lobpcg": ["lobpcg"],
}


def _cap_k(k: int, size: int) -> int:
    kk = int(min(k, size - 2))
    if kk < 1:
        raise HKSError(f"cannot compute eigenpairs of a problem of size {size}")
    return kk


# The reduced solve's ARPACK tolerance and Lanczos vectors.  The reduced
# eigenvalues are a Rayleigh-Ritz approximation of the operator's, 1e-4 to 1e-3
# above them (0.1 % at 5k points, 100 eigenpairs): converging them to machine
# precision buys nothing.  Machine precision with ARPACK's default 2k+1 vectors
# (201) took 253 shift-invert solves at 5k points (1875 unknowns); 1e-10 with
# k + 40 vectors 221, the eigenvalues the same to 4e-15, 0.35 s against 0.42-0.46 s
# of eigsh (median of 8, one thread, loaded machine).  A smaller Krylov space
# restarts more often, and a restart is where ARPACK tests convergence: with
# 201 vectors it converged at its first restart whatever the tolerance (253
# solves at 1e-10 too).  The residuals stay ~1e-11 (spectrum_is_sane wants
# <= 1e-6).
#
# Measured at 5k points (1875 unknowns, 100 eigenpairs, one thread) and not
# built: a dense generalized eigensolve (scipy.linalg.eigh of the reduced pair,
# driver "gvx" with subset_by_index) took 1.8 s, "gvd" 3.2 s, a Cholesky of Mr
# and "evr" 1.5 s, against ~0.4 s for ARPACK with the factor, so the crossover is
# far below the problems the rule builds; a block shift-invert Krylov method
# (blocks of 10-30 solved together, full reorthogonalisation, no restart)
# needed 350-540 vectors to reach residuals of 1e-11 and took 1.0-1.1 s;
# dropping the reduced matrix's small entries (28 % of them below 1e-4 of the
# diagonal's scale) cut the factor by only 17 % and lost the zero eigenvalue and
# positive definiteness.
REDUCED_TOL = 1e-10
REDUCED_EXTRA_LANCZOS = 40


def _reduced_lanczos_vectors(k: int, size: int) -> int:
    """ARPACK's ncv for a reduced solve: k + REDUCED_EXTRA_LANCZOS, at most its default."""
    return int(min(size - 1, max(20, 2 * k + 1), k + REDUCED_EXTRA_LANCZOS))


def _solve(
    A: sparse.csc_matrix,
    B: sparse.csc_matrix | None,
    k: int,
    seed: int,
    solver: str,
    tol: float,
    ncv: int | None = None,
) -> tuple[np.ndarray, np.ndarray, str, list[str]]:
    """k smallest eigenpairs of A x = lambda B x (B = I if None), with fallbacks."""
    n = A.shape[0]
    Bm = sparse.identity(n, format="csc") if B is None else B
    # shift just below zero so that A - sigma B is positive definite; the
    # diagonal sets the units (1/t for a Gaussian kernel)
    scale = float(np.max(np.abs(A.diagonal()) / np.maximum(Bm.diagonal(), 1e-300))) or 1.0
    sigma = -1e-6 * scale
    v0 = np.random.default_rng(seed).standard_normal(n)
    attempts = [s for s in _SOLVER_ORDER[solver] if s != "cholmod" or HAVE_CHOLMOD]
    errors: list[str] = []
    for name in attempts:
        try:
            if name == "lobpcg":
                vals, vecs = _lobpcg(A, B, k, seed)
            else:
                opinv = _shift_invert_operator(
                    (A - sigma * Bm).tocsc(), name, reduced=B is not None
                )
                vals, vecs = sla.eigsh(
                    A,
                    k=k,
                    M=None if B is None else _bare_product(B),
                    sigma=sigma,
                    which="LM",
                    OPinv=opinv,
                    v0=v0,
                    tol=tol,
                    ncv=ncv,
                    maxiter=max(1000, 20 * k),
                )
            return vals, vecs, name, errors
        except (
            sla.ArpackNoConvergence,
            sla.ArpackError,
            RuntimeError,
            ValueError,
            np.linalg.LinAlgError,
            *(_cholmod_errors()),
        ) as exc:
            errors.append(f"{name}: {exc}")
    raise SolverError("the eigensolver failed: " + "; ".join(errors), errors=errors)


def _cholmod_errors() -> tuple[type[BaseException], ...]:
    return (CholmodError, CholmodNotPositiveDefiniteError) if HAVE_CHOLMOD else ()


# A reduced problem up to this size gets a simplicial CHOLMOD factor with a METIS
# ordering instead of the default supernodal one.  Its ~250 Lanczos solves
# dominate (a factor of 0.7 M entries at 5k points, 1.1 M at 20k, 100
# eigenpairs): the supernodal solve goes through the system's reference BLAS
# (libblas3, not OpenBLAS) one small front at a time, the simplicial one is a
# plain loop over the columns, and METIS leaves 3-8 % less fill than AMD.
# Whole laplacian_spectrum(op), one thread, fastest of 3 on a loaded machine:
# 0.89 s against 1.04 s at 5k points (1875 unknowns), 2.52 s against 2.91 s at
# 20k (3000).  The simplicial factorisation itself is 2-3x slower, so larger
# problems (not measured) and the exact solve keep the supernodal factor.
SIMPLICIAL_MAX_UNKNOWNS = 3000


def _shift_invert_operator(A: sparse.csc_matrix, name: str, *, reduced: bool) -> sla.LinearOperator:
    """``x -> A^-1 x`` for the shifted, positive definite ``A``."""
    n = A.shape[0]
    if name == "cholmod" and reduced and n <= SIMPLICIAL_MAX_UNKNOWNS:
        try:
            solve = _cholmod_cholesky(A, mode="simplicial", ordering_method="metis")
        except CholmodNotPositiveDefiniteError:
            raise
        except CholmodError:  # a CHOLMOD built without METIS
            solve = _cholmod_cholesky(A, mode="simplicial")
    elif name == "cholmod":
        solve = _cholmod_cholesky(A)
    else:
        solve = sla.splu(A, permc_spec="COLAMD").solve
    return _BareOperator(n, lambda x: solve(np.asarray(x, dtype=np.float64)))


class _BareOperator(sla.LinearOperator):
    """A LinearOperator whose ``matvec`` is ``f`` itself, for ARPACK's loop.

    ARPACK's reverse communication calls ``matvec`` once a Lanczos step for the
    solve and ~3 times for the B-products (665 calls at 5k points, 100
    eigenpairs); the generic ``LinearOperator.matvec`` -> ``matmat`` ->
    ``spmatrix.dot`` chain cost ~60 us a call on top of a 95 us product.  ARPACK
    hands over 1-D float64 slices of its work array, so the checks it skips
    had nothing to do.
    """

    def __init__(self, n: int, f: Any) -> None:
        super().__init__(np.dtype(np.float64), (n, n))
        self._f = f

    def matvec(self, x: np.ndarray) -> np.ndarray:
        return self._f(x)

    def _matvec(self, x: np.ndarray) -> np.ndarray:
        return self._f(x)


def _bare_product(B: sparse.csc_matrix) -> _BareOperator:
    """``x -> B x`` for a symmetric ``B`` as a bare operator (:class:`_BareOperator`).

    The CSC arrays of a symmetric matrix are its CSR arrays; the CSR product
    adds each row's terms in the same (column) order as the CSC one, so the
    bits are the same (checked in tests/core/test_spectrum.py).
    """
    Bcsr = sparse.csr_matrix((B.data, B.indices, B.indptr), shape=B.shape)
    return _BareOperator(B.shape[0], Bcsr.__matmul__)


def _lobpcg(
    A: sparse.csc_matrix, B: sparse.csc_matrix | None, k: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """LOBPCG with a Jacobi preconditioner: slow, but needs no factorisation."""
    n = A.shape[0]
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, min(n - 1, k + max(5, k // 5))))
    d = A.diagonal()
    Minv = sparse.diags(1.0 / np.where(d > 0, d, 1.0))
    vals, vecs = sla.lobpcg(A, X, B=B, M=Minv, largest=False, tol=1e-9, maxiter=2000)
    idx = np.argsort(vals)[:k]
    return vals[idx], vecs[:, idx]


def _fix_signs(phi: np.ndarray) -> None:
    """Make the largest-magnitude entry of each column positive (in place)."""
    rows = np.argmax(np.abs(phi), axis=0)
    signs = np.sign(phi[rows, np.arange(phi.shape[1])])
    signs[signs == 0] = 1.0
    phi *= signs


def _residuals(Ax: np.ndarray, Bx: np.ndarray, vals: np.ndarray) -> np.ndarray:
    """||A x - lambda B x|| / (max(lambda, 1) ||B x||) for every pair, from A x and B x."""
    R = Ax - Bx * vals[None, :]
    bx = np.linalg.norm(Bx, axis=0)
    return np.linalg.norm(R, axis=0) / (np.maximum(np.abs(vals), 1.0) * np.maximum(bx, 1e-300))


def _symmetric_part(A: sparse.csr_matrix) -> sparse.csc_matrix:
    """``(A + A^T) / 2`` in CSC, without a format conversion.

    ``a_ij + a_ji`` is the same float both ways, so the CSR arrays of the sum
    are those of its CSC form too.
    """
    S = sparse.csr_matrix(A + A.T)
    S.data *= 0.5
    S.sort_indices()
    return sparse.csc_matrix((S.data, S.indices, S.indptr), shape=S.shape)


def _diagnostics(
    m: np.ndarray,
    vals: np.ndarray,
    phi: np.ndarray,
    res: np.ndarray,
    full_res: np.ndarray,
    solver: str,
    seconds: float,
    errors: list[str],
) -> SpectrumDiagnostics:
    lam_k = max(abs(vals[-1]), 1e-300)
    n_zero = int(np.sum(np.abs(vals) <= ZERO_TOL * lam_k))
    warnings = [f"fallback after {e}" for e in errors]
    max_res = float(res.max()) if res.size else 0.0
    if not np.all(np.isfinite(phi)) or not np.all(np.isfinite(vals)):
        raise SolverError("the eigenpairs contain NaN", partial=vals)
    if max_res > 1e-6:
        warnings.append(f"large eigen-residual {max_res:.2e}")
    if vals[0] < -ZERO_TOL * lam_k:
        warnings.append(f"negative eigenvalue {vals[0]:.3e}: the operator is not PSD")
    if n_zero > 1:
        warnings.append(
            f"{n_zero} near-zero eigenvalues: the cloud has {n_zero} "
            "connected components at this kernel width"
        )
    if n_zero == 0:
        warnings.append("no zero eigenvalue: rows of L do not sum to zero")
    return SpectrumDiagnostics(
        max_residual=max_res,
        n_zero=n_zero,
        total_mass=float(m.sum()),
        solver=solver,
        seconds=seconds,
        min_eigenvalue=float(vals[0]),
        full_residual=float(full_res.max()) if full_res.size else 0.0,
        warnings=warnings,
    )
