"""Features precomputed by the worker so that queries are lookups.

One-ring maxima are computed here at *every* stored scale, once.  Measured at
1e5 points on a busy 2-core machine: ~30 ms a scale from a Fortran-ordered
signature (50 ms from a C-ordered one: the gathers then stride 800 bytes), so
100 scales add ~3 s to a job of 12-30 s.  In exchange every ``GET .../maxima``
is a slice of a small array (~3 ms end to end) instead of a 30 ms pass over
the (n, k_nn) neighbour graph inside a request handler.

Later features (persistence of maxima, segments) add a function here that
returns more arrays for the store; the service reads them by name.
"""

from __future__ import annotations

import numpy as np

from hks.features import one_ring_maxima
from jobs.store import Artifact


def one_ring_all_scales(signature: np.ndarray, neighbors: np.ndarray) -> dict[str, np.ndarray]:
    """One-ring maxima of each column of ``signature``, as a ragged pair of arrays.

    Parameters
    ----------
    signature : ndarray of shape (n_points, n_times)
        Best in Fortran order (each column contiguous).
    neighbors : ndarray of shape (n_points, k_nn)

    Returns
    -------
    dict with ``Artifact.ONE_RING_INDEX`` (all maxima, scale by scale, each
    scale's by decreasing value) and ``Artifact.ONE_RING_OFFSETS`` of shape
    (n_times + 1,).
    """
    per_scale = [
        one_ring_maxima(signature[:, j], neighbors).astype(np.int64)
        for j in range(signature.shape[1])
    ]
    offsets = np.zeros(len(per_scale) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(m) for m in per_scale])
    index = np.concatenate(per_scale) if per_scale else np.zeros(0, dtype=np.int64)
    return {Artifact.ONE_RING_INDEX: index, Artifact.ONE_RING_OFFSETS: offsets}
