"""Features precomputed by the worker so that queries are lookups.

One-ring maxima are computed here at *every* stored scale, once, by one
compiled pass (hks.features.one_ring_maxima_all_scales): ~1.1 s for 100 scales
at 1e5 points on a busy 2-core machine, against ~2.4 s for 100 NumPy passes.
In exchange every ``GET .../maxima`` is a slice of a small array (~3 ms end
to end) instead of a 30 ms pass over the (n, k_nn) neighbour graph inside a
request handler.

Later features (persistence of maxima, segments) add a function here that
returns more arrays for the store; the service reads them by name.
"""

from __future__ import annotations

import numpy as np

from hks.features import one_ring_maxima_all_scales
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
    index, offsets = one_ring_maxima_all_scales(signature, neighbors)
    return {Artifact.ONE_RING_INDEX: index, Artifact.ONE_RING_OFFSETS: offsets}
