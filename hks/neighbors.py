"""Neighbour search, local frames and sampling size.

Everything here is deterministic: ``scipy.spatial.cKDTree`` returns neighbours
sorted by distance with ties broken by index, whatever the thread count.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numba import njit, prange
from scipy import sparse
from scipy.spatial import cKDTree

from .errors import DegenerateGeometryError, TooFewPointsError


@dataclass(frozen=True)
class LocalFrames:
    """kNN neighbourhood and PCA frame of every point.

    Attributes
    ----------
    neighbors : ndarray of shape (n, k)
        Indices of the k nearest other points, nearest first.
    distances : ndarray of shape (n, k)
    normals, e1, e2 : ndarray of shape (n, 3)
        PCA normal (smallest variance) and tangent basis (largest, middle).
    planarity : ndarray of shape (n,)
        Smallest over middle covariance eigenvalue: 0 on a plane, 1 for isotropic
        noise; large values flag points where no tangent plane exists.
    """

    neighbors: np.ndarray
    distances: np.ndarray
    normals: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    planarity: np.ndarray


def query_workers() -> int:
    """Threads of a KD-tree query: numba's thread count, the core's one thread budget.

    ``workers=-1`` started a thread per core whatever the caller's setting (the
    worker's ``cores // W``, the bench's ``--threads``); at a few thousand points
    the thread starts and joins cost more than they save, and on a loaded
    machine each start waits for a free core.  The neighbours do not depend on
    the thread count.
    """
    return int(numba.get_num_threads())


def build_tree(points: np.ndarray) -> cKDTree:
    # balanced_tree/compact_nodes are the defaults; copy_data keeps the tree valid
    # even if the caller mutates its array later.
    return cKDTree(points, copy_data=True)


def local_frames(points: np.ndarray, k: int, tree: cKDTree | None = None) -> LocalFrames:
    """kNN and PCA tangent frames for every point."""
    n = points.shape[0]
    if n < k + 1:
        raise TooFewPointsError(
            f"the cloud has {n} points; the neighbourhood needs at least {k + 1}",
            n_points=n,
            required=k + 1,
        )
    tree = tree or build_tree(points)
    dist, idx = tree.query(points, k=k + 1, workers=query_workers())
    # column 0 is the point itself (distance 0, duplicates were removed upstream)
    dist, idx = dist[:, 1:], idx[:, 1:].astype(np.int64)
    w, vecs = neighborhood_pca(points, idx, relative_to=points)
    normals = np.ascontiguousarray(vecs[:, :, 0])
    e2 = np.ascontiguousarray(vecs[:, :, 1])
    e1 = np.ascontiguousarray(vecs[:, :, 2])
    with np.errstate(invalid="ignore", divide="ignore"):
        planarity = np.where(w[:, 1] > 0, w[:, 0] / w[:, 1], np.inf)
    if not np.any(w[:, 1] > 1e-14 * np.maximum(w[:, 2], 1e-300)):
        raise DegenerateGeometryError(
            "the points are collinear or identical: no neighbourhood spans a surface",
        )
    return LocalFrames(idx, dist, normals, e1, e2, planarity)


def neighborhood_pca(
    points: np.ndarray,
    neighborhoods: np.ndarray,
    *,
    relative_to: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """PCA of each neighbourhood: the one normal estimator of the core.

    Parameters
    ----------
    points : ndarray of shape (n, 3)
    neighborhoods : ndarray of shape (m, k)
        Row ``i``: the indices of neighbourhood ``i`` (with or without its centre).
    relative_to : ndarray of shape (m, 3), optional
        Subtract these (the neighbourhoods' centres) before centring: the same
        covariance, with less cancellation far from the origin.
    weights : ndarray of shape (m, k), optional
        Per-member weights (a 0/1 mask keeps a subset: the same-sheet
        neighbours of :mod:`hks.surface_graph`); the covariance is then divided
        by the row's total weight (rows of weight 0 give a zero covariance).

    Returns
    -------
    eigenvalues : ndarray of shape (m, 3)
        Of the covariance (divided by ``k``), ascending.
    eigenvectors : ndarray of shape (m, 3, 3)
        Column ``[:, :, 0]`` is the normal (least variance), ``[:, :, 2]`` the
        direction of most variance.
    """
    if weights is None and points.dtype == np.float64:
        origin = np.zeros((1, 3)) if relative_to is None else relative_to
        cov = _covariances(points, neighborhoods, origin.astype(np.float64, copy=False))
        w, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
        return w, vecs
    nb = points[neighborhoods]
    if relative_to is not None:
        nb = nb - relative_to[:, None, :]
    if weights is None:
        centred = nb - nb.mean(axis=1, keepdims=True)
        cov = np.einsum("nki,nkj->nij", centred, centred) / neighborhoods.shape[1]
    else:
        total = np.maximum(weights.sum(axis=1), 1e-300)
        mean = np.einsum("nk,nki->ni", weights, nb) / total[:, None]
        centred = nb - mean[:, None, :]
        cov = np.einsum("nk,nki,nkj->nij", weights, centred, centred) / total[:, None, None]
    w, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
    return w, vecs


@njit(cache=True, parallel=True)
def _covariances(points: np.ndarray, neighborhoods: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """The unweighted covariances of :func:`neighborhood_pca`, compiled.

    The NumPy form (a gather of the (m, k, 3) neighbourhoods, their mean, an
    einsum) took 0.8 s of the 1.05 s of :func:`local_frames` at 100k points.
    The same operations in the same order: each neighbour less its origin
    (``origin`` of one row: the same for all), the mean summed over k in
    order and divided by k, the products summed over k in order from zero and
    divided by k, so the covariances are those of the NumPy form bit for bit
    (tests/core/test_normals.py).
    """
    m, k = neighborhoods.shape
    out = np.empty((m, 3, 3))
    step = 1 if origin.shape[0] > 1 else 0  # one origin a row, or one for all
    for p in prange(m):
        o = p * step
        nb = np.empty((k, 3))
        for a in range(k):
            for c in range(3):
                nb[a, c] = points[neighborhoods[p, a], c] - origin[o, c]
        for c in range(3):
            mean = 0.0
            for a in range(k):
                mean += nb[a, c]
            mean /= k
            for a in range(k):
                nb[a, c] -= mean
        for i in range(3):
            for j in range(3):
                acc = 0.0
                for a in range(k):
                    acc += nb[a, i] * nb[a, j]
                out[p, i, j] = acc / k
    return out


def radius_graph(
    points: np.ndarray, radius: float, *, tree: cKDTree | None = None, k_guess: int = 64
) -> sparse.csr_matrix:
    """Squared distances to all other points within ``radius``, as CSR.

    Uses batched kNN queries with an upper distance bound (fast and threaded) and
    re-queries only the rows whose neighbourhood overflowed ``k``.
    """
    tree = tree or build_tree(points)
    n = points.shape[0]
    rows_left = np.arange(n)
    k = max(int(k_guess), 8)
    # each pass's rows as CSR rows, those that overflowed left empty (row-major
    # masking keeps a row's entries together; no COO round trip, no copy of
    # the query's arrays): at 100k points the COO build, its duplicate search
    # and the per-entry row ids cost 2.3 s against 0.9 s for the query itself
    passes, counts, cols, d2 = [], [], [], []
    while rows_left.size:
        kk = min(k + 1, n)
        d, j = tree.query(
            points[rows_left], k=kk, distance_upper_bound=radius, workers=query_workers()
        )
        full = np.isfinite(d[:, -1]) & (kk < n)
        keep = np.isfinite(d) & (j != rows_left[:, None])
        keep[full] = False
        passes.append(rows_left)
        counts.append(keep.sum(axis=1))
        cols.append(j[keep])
        d2.append(d[keep] ** 2)
        rows_left = rows_left[full]
        k *= 2
    slots = np.concatenate(counts)
    indptr = np.zeros(slots.size + 1, dtype=np.int64)
    np.cumsum(slots, out=indptr[1:])
    g = sparse.csr_matrix((np.concatenate(d2), np.concatenate(cols), indptr), shape=(slots.size, n))
    if len(passes) > 1:  # every row from its last pass
        final = np.empty(n, dtype=np.int64)
        offset = 0
        for rows in passes:
            final[rows] = offset + np.arange(rows.size)
            offset += rows.size
        g = g[final]
    g.sort_indices()
    return g
