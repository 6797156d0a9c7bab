"""Helpers shared by the sharp-feature studies: references, eigen-solves, tables.

Only public ``hks`` functions are used, so that the studies measure what the
service computes.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import sparse
from scipy.sparse import linalg as sla
from scipy.spatial import cKDTree

import hks
from hks.signature import heat_kernel_signature


@dataclass
class Eig:
    """Eigenpairs of a point-cloud or mesh Laplacian, eigenvectors mass-normalised.

    Attributes
    ----------
    values : ndarray of shape (k,)
        Real parts, ascending.
    vectors : ndarray of shape (n, k)
        ``sum_p mass_p phi_p^2 = 1`` for each column.
    mass : ndarray of shape (n,)
    seconds : float
    max_imag : float
        Largest |imaginary part| of the eigenvalues (0 for symmetric solves).
    """

    values: np.ndarray
    vectors: np.ndarray
    mass: np.ndarray
    seconds: float
    max_imag: float = 0.0

    def hks(self, times: np.ndarray) -> np.ndarray:
        """HKS of shape (n, len(times))."""
        spec = hks.Spectrum(self.values, self.vectors, self.mass, _NO_DIAG)
        return heat_kernel_signature(spec, np.asarray(times))


_NO_DIAG = hks.SpectrumDiagnostics(
    max_residual=0.0, n_zero=0, total_mass=0.0, solver="", seconds=0.0, min_eigenvalue=0.0
)


def cotan_laplacian(
    verts: np.ndarray, faces: np.ndarray
) -> tuple[sparse.csr_matrix, sparse.dia_matrix]:
    """Cotangent stiffness and barycentric lumped mass of a triangle mesh.

    Returns
    -------
    L : csr_matrix of shape (v, v)
        PSD, rows sum to zero.
    M : dia_matrix of shape (v, v)
        A third of the adjacent triangles' area at each vertex.
    """
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = v.shape[0]
    rows, cols, vals = [], [], []
    for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        # the angle at c is opposite the edge (a, b)
        u = v[f[:, a]] - v[f[:, c]]
        w = v[f[:, b]] - v[f[:, c]]
        cot = np.einsum("ij,ij->i", u, w) / np.linalg.norm(np.cross(u, w), axis=1)
        rows += [f[:, a], f[:, b]]
        cols += [f[:, b], f[:, a]]
        vals += [-0.5 * cot, -0.5 * cot]
    W = sparse.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )
    L = (sparse.diags(-np.asarray(W.sum(axis=1)).ravel()) + W).tocsr()
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    m = np.bincount(f.ravel(), weights=np.repeat(area / 3, 3), minlength=n)
    return L, sparse.diags(m).todia()


def symmetric_eig(L: sparse.spmatrix, M: sparse.spmatrix, k: int) -> Eig:
    """k smallest eigenpairs of a symmetric PSD operator (the service's solver)."""
    t0 = time.perf_counter()
    spec = hks.laplacian_spectrum(L, M, n_eigenpairs=k, seed=0)
    return Eig(spec.eigenvalues, spec.eigenvectors, spec.mass, time.perf_counter() - t0)


def general_eig(L: sparse.spmatrix, areas: np.ndarray, k: int) -> Eig:
    """k smallest eigenvalues of a non-symmetric (or non-PSD) per-area operator.

    Used for ``"pcl"`` (asymmetric) and ``"spcl_average"`` (symmetric, not a
    Laplacian): shift-invert ARPACK around a small negative shift, real parts
    kept (the imaginary parts are reported by the caller when it cares), the
    eigenvectors then normalised with the point areas so that their HKS is a
    density per unit area like the others'.
    """
    t0 = time.perf_counter()
    A = sparse.csc_matrix(L, dtype=np.float64)
    n = A.shape[0]
    scale = float(np.max(np.abs(A.diagonal())))
    sigma = -1e-3 * scale
    v0 = np.random.default_rng(0).standard_normal(n)
    if abs(A - A.T).max() <= 1e-12 * scale:
        # symmetric but not PSD (the literal average): Lanczos is much faster
        vals, vecs = sla.eigsh(A, k=k, sigma=sigma, which="LM", v0=v0, maxiter=5000)
    else:
        vals, vecs = sla.eigs(A, k=k, sigma=sigma, which="LM", v0=v0, maxiter=5000)
    vals = np.asarray(vals, dtype=np.complex128)
    vecs = np.asarray(vecs, dtype=np.complex128)
    order = np.argsort(vals.real)
    vals, vecs = vals[order], vecs[:, order]
    # ARPACK returns each (real) eigenvector times an arbitrary complex phase:
    # rotate the largest entry onto the real axis before taking the real part
    big = vecs[np.argmax(np.abs(vecs), axis=0), np.arange(vecs.shape[1])]
    phi = (vecs * np.exp(-1j * np.angle(big))[None, :]).real
    norms = np.sqrt(np.einsum("ij,i,ij->j", phi, areas, phi))
    phi = phi / np.where(norms > 0, norms, 1.0)
    return Eig(
        vals.real.copy(),
        phi,
        np.asarray(areas, dtype=np.float64),
        time.perf_counter() - t0,
        float(np.abs(vals.imag).max()),
    )


def spcl_average_from_pcl(L_pcl: sparse.spmatrix) -> sparse.csr_matrix:
    """The literal cross-diagonal average of a PCL, diagonal kept.

    Equal to ``estimate_operator(..., method="spcl_average").L`` (same patches),
    without building the expensive PCL twice.
    """
    L = sparse.csr_matrix(L_pcl)
    D = sparse.diags(L.diagonal())
    off = L - D
    return (D + (off + off.T) * 0.5).tocsr()


def interpolate(
    verts: np.ndarray, values: np.ndarray, points: np.ndarray, k: int = 4
) -> np.ndarray:
    """Inverse-distance interpolation of per-vertex ``values`` (v, ...) at ``points``."""
    d, j = cKDTree(verts).query(points, k=k, workers=-1)
    w = 1.0 / np.maximum(d, 1e-12)
    w /= w.sum(axis=1, keepdims=True)
    vals = np.asarray(values)
    if vals.ndim == 1:
        return np.einsum("pk,pk->p", w, vals[j])
    return np.einsum("pk,pk...->p...", w, vals[j])


def relative_eig_error(values: np.ndarray, ref: np.ndarray, skip: int = 1) -> np.ndarray:
    """|lambda_i - ref_i| / ref_i for i >= skip (the zero mode has no scale)."""
    m = min(values.size, ref.size)
    return np.abs(values[skip:m] - ref[skip:m]) / ref[skip:m]


def markdown_table(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None) -> str:
    """A GitHub markdown table of ``rows`` (floats to 4 significant digits)."""
    if not rows:
        return "(no rows)\n"
    cols = list(columns or rows[0].keys())

    def fmt(x: Any) -> str:
        if isinstance(x, float):
            if math.isnan(x):
                return "–"
            if x != 0 and (abs(x) >= 1e5 or abs(x) < 1e-3):
                return f"{x:.3g}"
            return f"{x:.4g}"
        return str(x)

    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_json(path: Path, data: Any) -> None:
    def default(o: Any) -> Any:
        if isinstance(o, np.integer):
            return int(o)
        if isinstance(o, np.floating):
            return None if not np.isfinite(o) else float(o)
        if isinstance(o, np.ndarray):
            return o.tolist()
        raise TypeError(type(o))

    path.write_text(json.dumps(data, indent=1, default=default, allow_nan=False) + "\n")


def clean_floats(obj: Any) -> Any:
    """Replace NaN/inf floats by None, recursively (strict JSON)."""
    if isinstance(obj, dict):
        return {k: clean_floats(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [clean_floats(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    return obj
