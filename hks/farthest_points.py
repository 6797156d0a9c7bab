"""Farthest-point sampling: the one implementation (reduced basis, feature sets).

Greedy: each point chosen is the one farthest from those chosen before, starting
from the point farthest from the centroid.  Only distances enter, so the sample
does not depend on the pose; ties go to the lowest index, so it is deterministic.
"""

from __future__ import annotations

import numpy as np
from numba import njit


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
