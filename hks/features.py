"""Features of a signature over the neighbour graph: one-ring maxima.

Persistence-based ranking and segmentation build on the same graph.
"""

from __future__ import annotations

import numpy as np

from .errors import HKSError


def one_ring_maxima(values: np.ndarray, neighbors: np.ndarray) -> np.ndarray:
    """Points whose value is strictly greater than every neighbour's.

    Ties are broken by index (a point beats an equal neighbour with a larger
    index), so a plateau yields exactly one maximum and the result is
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
    idx = np.arange(v.shape[0])
    nv = v[nb]
    beats = (v[:, None] > nv) | ((v[:, None] == nv) & (idx[:, None] < nb))
    is_max = beats.all(axis=1)
    m = idx[is_max]
    order = np.lexsort((m, -v[m]))
    return m[order]
