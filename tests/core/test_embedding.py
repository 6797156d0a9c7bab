"""Classical MDS, Isomap and kNN labels: exact on Euclidean input, deterministic."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import pdist, squareform

from hks.embedding import classical_mds, embed, isomap, knn_predict
from hks.errors import HKSError


def test_mds_recovers_planar_distances():
    rng = np.random.default_rng(0)
    X = rng.standard_normal((20, 2))
    D = squareform(pdist(X))
    Y = classical_mds(D, n_components=2)
    np.testing.assert_allclose(squareform(pdist(Y)), D, atol=1e-9)
    np.testing.assert_array_equal(Y, classical_mds(D, n_components=2))
    Y3 = embed(X, method="mds", n_components=3)
    assert Y3.shape == (20, 3)
    np.testing.assert_allclose(Y3[:, 2], 0.0, atol=1e-6)


def test_isomap_unrolls_an_arc():
    th = np.linspace(0, 1.5 * np.pi, 40)
    X = np.column_stack([np.cos(th), np.sin(th)])
    Y = isomap(squareform(pdist(X)), n_components=1, n_neighbors=3)
    # the 1-D coordinate is monotone in the arc parameter and spans its length
    assert np.all(np.diff(Y[:, 0]) > 0) or np.all(np.diff(Y[:, 0]) < 0)
    np.testing.assert_allclose(np.ptp(Y[:, 0]), 1.5 * np.pi, rtol=0.01)
    # two far clusters stay finite (the spanning tree joins them)
    Z = np.vstack([X, X + 100.0])
    assert np.all(np.isfinite(embed(Z, method="isomap", n_neighbors=3)))


def test_knn_predict():
    d = np.array([0.1, 0.2, 0.3, 0.35, 5.0])
    labels = ["a", "b", "b", None, "a"]
    p = knn_predict(d, labels, k=3)
    assert p.label == "b" and 0.5 < p.confidence < 1.0
    assert p.neighbors.tolist() == [0, 1, 2]
    assert knn_predict(d, labels, k=1).label == "a"
    assert knn_predict(d, [None] * 5).label is None
    with pytest.raises(HKSError):
        knn_predict(d, labels[:2])
    with pytest.raises(HKSError):
        embed(np.zeros((3, 3)), method="lle")
