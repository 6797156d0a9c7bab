"""Features of a signature over the neighbour graph: one-ring maxima.

Persistence-based ranking and segmentation build on the same graph.
"""

from __future__ import annotations

import numpy as np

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
