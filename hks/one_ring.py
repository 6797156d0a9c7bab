"""Features of a signature over the neighbour graph: one-ring maxima.

Persistence-based ranking and segmentation build on the same graph.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .errors import HKSError


def one_ring_maxima(values: np.ndarray, neighbors: np.ndarray) -> np.ndarray:
    """Points whose value beats every neighbour's on the symmetrised kNN graph.

    p and q are neighbours when either is among the other's k nearest: on the
    directed kNN two nearby points could each miss the other and both count as
    maxima.  Ties are broken by index (a point beats an equal neighbour with a
    larger index), so a plateau yields exactly one maximum and the result is
    deterministic.

    Parameters
    ----------
    values : ndarray of shape (n,)
    neighbors : ndarray of shape (n, k)
        kNN indices (the point itself excluded).

    Returns
    -------
    indices : ndarray of shape (m,)
        Maxima sorted by decreasing value (then increasing index).
    """
    v = np.asarray(values, dtype=np.float64)
    nb = np.asarray(neighbors)
    if nb.ndim != 2 or nb.shape[0] != v.shape[0]:
        raise HKSError("neighbors must have shape (n, k) matching values")
    n = v.shape[0]
    p = np.repeat(np.arange(n), nb.shape[1])
    q = nb.ravel()
    # "beats" is a strict total order (value, then lower index), so on every
    # edge exactly one end fails to be a maximum
    beats = (v[p] > v[q]) | ((v[p] == v[q]) & (p < q))
    fails = np.zeros(n, dtype=bool)
    fails[p[~beats]] = True
    fails[q[beats]] = True
    m = np.flatnonzero(~fails)
    order = np.lexsort((m, -v[m]))
    return m[order]


def one_ring_maxima_all_scales(
    signature: np.ndarray, neighbors: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`one_ring_maxima` of every column of ``signature`` at once.

    A compiled pass over the edges per scale, the scales in parallel: at 1e5
    points and 100 scales it replaces 100 NumPy passes (~24 ms each) by one call.

    Parameters
    ----------
    signature : ndarray of shape (n, n_times)
    neighbors : ndarray of shape (n, k)

    Returns
    -------
    index : ndarray of shape (total,)
        The maxima of scale 0, then of scale 1, ..., each scale's by decreasing
        value (then increasing index) — the same order as :func:`one_ring_maxima`.
    offsets : ndarray of shape (n_times + 1,)
        Scale j's maxima are ``index[offsets[j]:offsets[j + 1]]``.
    """
    sig = np.asarray(signature, dtype=np.float64)
    nb = np.ascontiguousarray(neighbors, dtype=np.int64)
    if sig.ndim != 2 or nb.ndim != 2 or nb.shape[0] != sig.shape[0]:
        raise HKSError("signature must be (n, n_times) and neighbors (n, k) with the same n")
    is_max = _one_ring_masks(np.asfortranarray(sig), nb)
    counts = is_max.sum(axis=0)
    offsets = np.zeros(sig.shape[1] + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(counts)
    index = _collect_sorted(np.asfortranarray(sig), is_max, offsets)
    return index, offsets


@njit(cache=True, parallel=True)
def _one_ring_masks(sig: np.ndarray, nb: np.ndarray) -> np.ndarray:
    n, k = nb.shape
    n_times = sig.shape[1]
    out = np.ones((n, n_times), dtype=np.bool_)
    for j in prange(n_times):
        for p in range(n):
            vp = sig[p, j]
            for a in range(k):
                q = nb[p, a]
                vq = sig[q, j]
                # strict total order: (value, then lower index); exactly one end
                # of every edge is not a maximum
                if vp > vq or (vp == vq and p < q):
                    out[q, j] = False
                else:
                    out[p, j] = False
    return out


@njit(cache=True, parallel=True)
def _collect_sorted(sig: np.ndarray, is_max: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    n_times = is_max.shape[1]
    index = np.empty(offsets[-1], dtype=np.int64)
    for j in prange(n_times):
        cand = np.flatnonzero(is_max[:, j])
        # stable sort on -value keeps increasing index among equal values
        order = np.argsort(-sig[cand, j], kind="mergesort")
        index[offsets[j] : offsets[j + 1]] = cand[order]
    return index
