"""Farthest-point sampling: the one implementation (reduced basis, feature sets).

In straight-line distance, or along a surface graph (the reduced basis of a
cloud with thin walls).

Greedy: each point chosen is the one farthest from those chosen before, starting
from the point farthest from the centroid.  Only distances enter, so the sample
does not depend on the pose; ties go to the lowest index, so it is deterministic.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from .surface_graph import _heap_pop, _heap_push, _heap_room


@njit(cache=True)
def _farthest_points(points: np.ndarray, m: int, start: int) -> np.ndarray:
    n = points.shape[0]
    dmin = np.full(n, np.inf)
    out = np.empty(m, dtype=np.int64)
    cur = start
    for i in range(m):
        out[i] = cur
        best = -1.0
        bi = 0
        px = points[cur, 0]
        py = points[cur, 1]
        pz = points[cur, 2]
        for j in range(n):
            dx = points[j, 0] - px
            dy = points[j, 1] - py
            dz = points[j, 2] - pz
            dd = dx * dx + dy * dy + dz * dz
            if dd < dmin[j]:
                dmin[j] = dd
            if dmin[j] > best:
                best = dmin[j]
                bi = j
        cur = bi
    return out


def farthest_point_sample(
    points: np.ndarray, count: int, *, start: int | None = None
) -> np.ndarray:
    """Indices of a farthest-point sample of ``points``, in the order chosen.

    Parameters
    ----------
    points : ndarray of shape (n, 3)
    count : int
        How many; more than ``n`` gives all ``n``, zero or less none.
    start : int, optional
        The first point; default the point farthest from the centroid.

    Returns
    -------
    ndarray of shape (min(count, n),), int64
    """
    P = np.ascontiguousarray(points, dtype=np.float64)
    n = P.shape[0]
    k = min(max(int(count), 0), n)
    if k == 0:
        return np.empty(0, dtype=np.int64)
    if start is None:
        c = P - P.mean(axis=0)
        start = int(np.argmax(np.einsum("ij,ij->i", c, c)))
    return np.asarray(_farthest_points(P, k, int(start)))


@njit(cache=True)
def _farthest_points_on_graph(
    indptr: np.ndarray,
    indices: np.ndarray,
    weights: np.ndarray,
    dmin: np.ndarray,
    m: int,
    start: int,
) -> np.ndarray:
    """Greedy farthest points in graph distance: one Dijkstra per pick, pruned where
    the distance to the picks so far does not drop (``dmin``: inf, 0 where never picked)."""
    n = indptr.shape[0] - 1
    out = np.empty(m, dtype=np.int64)
    cap = 64
    hd = np.empty(cap)
    hn = np.empty(cap, dtype=np.int64)
    cur = start
    for i in range(m):
        out[i] = cur
        dmin[cur] = 0.0
        size = _heap_push(hd, hn, 0, 0.0, cur)
        while size > 0:
            d, u, size = _heap_pop(hd, hn, size)
            if d > dmin[u]:
                continue
            for e in range(indptr[u], indptr[u + 1]):
                v = indices[e]
                nd = d + weights[e]
                if nd < dmin[v]:
                    dmin[v] = nd
                    hd, hn = _heap_room(hd, hn, size)
                    size = _heap_push(hd, hn, size, nd, v)
        # the farthest point; an unreached component (inf) first, ties to the lowest index
        best = -1.0
        bi = 0
        for j in range(n):
            if dmin[j] > best:
                best = dmin[j]
                bi = j
        cur = bi
    return out


def farthest_point_sample_on_graph(
    points: np.ndarray, graph: sparse.csr_matrix, count: int, *, min_component: int = 1
) -> np.ndarray:
    """Farthest-point sample in distance along ``graph`` (edge lengths), in the order chosen.

    On a thin wall the two faces are a wall thickness apart in a straight
    line but far apart along the surface, so each face gets its own samples
    (:mod:`hks.surface_graph` builds the graph).  Starts, like
    :func:`farthest_point_sample`, at the point farthest from the centroid
    (of those it may pick); a part of the graph not yet reached counts as
    infinitely far, so every component gets a sample before any gets a
    second, except components of fewer than ``min_component`` points, which
    get none (points the sheet tests cut off alone: a sample there would
    carry a basis function on a point or two).  At most as many samples as
    there are points in the components sampled.
    """
    P = np.ascontiguousarray(points, dtype=np.float64)
    g = sparse.csr_matrix(graph)
    _, label = connected_components(g, directed=False)
    eligible = np.bincount(label)[label] >= min_component
    k = min(max(int(count), 0), int(eligible.sum()))
    if k == 0:
        return np.empty(0, dtype=np.int64)
    c = P - P.mean(axis=0)
    start = int(np.argmax(np.where(eligible, np.einsum("ij,ij->i", c, c), -1.0)))
    return np.asarray(
        _farthest_points_on_graph(
            g.indptr.astype(np.int64),
            g.indices.astype(np.int64),
            g.data.astype(np.float64),
            np.where(eligible, np.inf, 0.0),
            k,
            start,
        )
    )
