"""Features precomputed by the worker so that queries are lookups.

One-ring maxima are computed here at *every* stored scale, once: at 1e5 points
one scale costs ~10 ms, so 100 scales add ~1 s to a job that takes minutes,
and every ``GET .../maxima`` becomes a slice of a small array instead of a
pass over the whole (n, k_nn) neighbour graph in a request handler.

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
