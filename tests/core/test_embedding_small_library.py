"""Why ``/v1/embedding`` gives the same coordinates for mds and isomap on a small
library (README, "Embedding"): with at most ``n_neighbors + 1`` clouds the kNN
graph is complete, every geodesic is the direct edge, and isomap is classical MDS."""

from __future__ import annotations

import numpy as np

from hks.embedding import embed


def _library(n: int) -> np.ndarray:
    rng = np.random.default_rng(15)
    return rng.standard_normal((n, 12))  # descriptors: no low-dimensional structure


def test_isomap_is_mds_while_the_knn_graph_is_complete() -> None:
    X = _library(6)  # six clouds, the default n_neighbors = 5: every cloud a neighbour
    mds = embed(X, method="mds", n_components=2)
    iso = embed(X, method="isomap", n_components=2, n_neighbors=5)
    np.testing.assert_allclose(iso, mds, rtol=1e-9, atol=1e-12)


def test_isomap_differs_once_the_graph_is_not_complete() -> None:
    X = _library(6)
    mds = embed(X, method="mds", n_components=2)
    iso = embed(X, method="isomap", n_components=2, n_neighbors=2)
    assert not np.allclose(iso, mds, atol=1e-3)
    # and with more clouds than n_neighbors + 1 at the default
    X = _library(30)
    assert not np.allclose(
        embed(X, method="isomap", n_components=2), embed(X, method="mds", n_components=2), atol=1e-3
    )
