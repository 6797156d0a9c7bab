"""Low-dimensional embeddings of a set of global descriptors, and kNN labels.

Classical MDS (Torgerson 1952) places the clouds so that Euclidean distances in
the plane (or space) approximate the descriptor distances as well as any linear
projection can; Isomap (Tenenbaum, de Silva & Langford 2000) first replaces
them by shortest paths in a kNN graph, which unrolls families that vary along a
curved path (a part whose one dimension grows).  Both need only numpy/scipy
and are deterministic: the eigenvectors' signs are fixed so that each
coordinate's largest-magnitude entry is positive.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import minimum_spanning_tree, shortest_path
from scipy.spatial.distance import pdist, squareform

from .errors import HKSError

EmbeddingMethod = Literal["mds", "isomap"]


def _as_distance_matrix(data: np.ndarray, *, metric_input: bool) -> np.ndarray:
    X = np.asarray(data, dtype=np.float64)
    if not np.all(np.isfinite(X)):
        raise HKSError("the descriptors or distances contain NaN or Inf")
    if metric_input:
        if X.ndim != 2 or X.shape[0] != X.shape[1]:
            raise HKSError(f"distances must be a square matrix, got {X.shape}")
        if np.any(X < 0) or np.any(np.abs(np.diag(X)) > 0):
            raise HKSError("distances must be non-negative with a zero diagonal")
        return 0.5 * (X + X.T)
    if X.ndim != 2:
        raise HKSError(f"descriptors must have shape (n_clouds, n_features), got {X.shape}")
    return squareform(pdist(X))


def classical_mds(distances: np.ndarray, *, n_components: int = 2) -> np.ndarray:
    """Classical (Torgerson) multidimensional scaling.

    Parameters
    ----------
    distances : ndarray of shape (n, n)
        Symmetric, non-negative, zero diagonal.
    n_components : int
        Dimension of the embedding (2 or 3 for display).

    Returns
    -------
    coordinates : ndarray of shape (n, n_components)
        Centred.  Directions with a non-positive eigenvalue of the centred Gram
        matrix (the distances are not Euclidean there) get zero coordinates.
    """
    D = _as_distance_matrix(distances, metric_input=True)
    n = D.shape[0]
    if n_components < 1:
        raise HKSError("n_components must be at least 1", n_components=n_components)
    if n == 0:
        return np.zeros((0, n_components))
    J = np.eye(n) - 1.0 / n
    B = -0.5 * J @ (D * D) @ J
    B = 0.5 * (B + B.T)  # eigh wants exact symmetry for reproducible output
    w, V = np.linalg.eigh(B)
    order = np.argsort(-w, kind="stable")[:n_components]
    w, V = w[order], V[:, order]
    rows = np.argmax(np.abs(V), axis=0)
    signs = np.sign(V[rows, np.arange(V.shape[1])])
    signs[signs == 0] = 1.0
    V = V * signs
    coords = V * np.sqrt(np.clip(w, 0.0, None))
    if coords.shape[1] < n_components:  # fewer clouds than components
        coords = np.hstack([coords, np.zeros((n, n_components - coords.shape[1]))])
    return coords


def geodesic_distances(distances: np.ndarray, *, n_neighbors: int = 5) -> np.ndarray:
    """Shortest-path distances in the kNN graph of a distance matrix (Isomap's step 1-2).

    The kNN graph is joined with the minimum spanning tree of the full distance
    matrix, which connects it without changing any distance within a well
    sampled family: isolated clusters are linked by their closest pair instead
    of producing infinite distances.

    Returns
    -------
    geodesic : ndarray of shape (n, n)
    """
    D = _as_distance_matrix(distances, metric_input=True)
    n = D.shape[0]
    if n_neighbors < 1:
        raise HKSError("n_neighbors must be at least 1", n_neighbors=n_neighbors)
    k = min(int(n_neighbors), n - 1)
    if n <= 1:
        return np.zeros((n, n))
    # stable argsort: equal distances resolved by index, so the graph is deterministic
    idx = np.argsort(D + np.diag(np.full(n, np.inf)), axis=1, kind="stable")[:, :k]
    rows = np.repeat(np.arange(n), k)
    knn = sparse.csr_matrix((D[rows, idx.ravel()], (rows, idx.ravel())), shape=(n, n))
    # an exact zero distance would vanish from a sparse graph; a tiny floor keeps the edge
    Dp = np.where(D > 0, D, np.finfo(np.float64).tiny)
    np.fill_diagonal(Dp, 0.0)
    mst = minimum_spanning_tree(sparse.csr_matrix(Dp))
    G = knn.maximum(knn.T).maximum(mst).maximum(mst.T)
    return np.asarray(shortest_path(G, method="D", directed=False))


def isomap(distances: np.ndarray, *, n_components: int = 2, n_neighbors: int = 5) -> np.ndarray:
    """Isomap: classical MDS of the kNN-graph geodesic distances.

    Parameters
    ----------
    distances : ndarray of shape (n, n)
    n_components : int
    n_neighbors : int

    Returns
    -------
    coordinates : ndarray of shape (n, n_components)
    """
    return classical_mds(
        geodesic_distances(distances, n_neighbors=n_neighbors), n_components=n_components
    )


def embed(
    data: np.ndarray,
    *,
    method: EmbeddingMethod = "mds",
    n_components: int = 2,
    n_neighbors: int = 5,
    precomputed: bool = False,
) -> np.ndarray:
    """Embed a set of clouds for display and clustering.

    Parameters
    ----------
    data : ndarray of shape (n, n_features) or (n, n)
        Global descriptor vectors (see :func:`hks.descriptors.descriptor_matrix`),
        or a distance matrix when ``precomputed``.
    method : {"mds", "isomap"}
    n_components : int
    n_neighbors : int
        Isomap's neighbourhood size.
    precomputed : bool

    Returns
    -------
    coordinates : ndarray of shape (n, n_components)
    """
    D = _as_distance_matrix(data, metric_input=precomputed)
    if method == "mds":
        return classical_mds(D, n_components=n_components)
    if method == "isomap":
        return isomap(D, n_components=n_components, n_neighbors=n_neighbors)
    raise HKSError(f"unknown embedding method {method!r}; use mds or isomap", method=method)


@dataclass(frozen=True)
class LabelPrediction:
    """A label predicted from labelled neighbours.

    Attributes
    ----------
    label : str or None
        The winning label, ``None`` when no neighbour is labelled.
    confidence : float
        Its share of the neighbours' total vote weight, in [0, 1].
    votes : dict of str to float
        Vote weight of every label among the neighbours.
    neighbors : ndarray of shape (k,), int64
        Indices (into the labelled set) of the neighbours used, nearest first.
    """

    label: str | None
    confidence: float
    votes: dict[str, float]
    neighbors: np.ndarray


def knn_predict(
    distances: np.ndarray, labels: Sequence[str | None], *, k: int = 5, weighted: bool = True
) -> LabelPrediction:
    """Predict a label from the labelled clouds nearest to a query.

    Parameters
    ----------
    distances : ndarray of shape (m,)
        Distance from the query to each cloud of the library.
    labels : sequence of str or None, length m
        Label of each library cloud; ``None`` for unlabelled ones (ignored).
    k : int
        Number of labelled neighbours that vote.
    weighted : bool
        Weight votes by ``1 / (d + d_ref)`` with ``d_ref`` the median of the
        neighbours' distances (a stable scale, so a zero distance does not get
        infinite weight); otherwise one vote each.

    Returns
    -------
    LabelPrediction
        Ties go to the label with the nearest member, then alphabetical order.
    """
    d = np.asarray(distances, dtype=np.float64).ravel()
    if d.shape[0] != len(labels):
        raise HKSError(f"{d.shape[0]} distances but {len(labels)} labels")
    if np.any(~np.isfinite(d)) or np.any(d < 0):
        raise HKSError("distances must be finite and non-negative")
    if k < 1:
        raise HKSError("k must be at least 1", k=k)
    have = np.array([lab is not None for lab in labels], dtype=bool)
    cand = np.flatnonzero(have)
    if cand.size == 0:
        return LabelPrediction(None, 0.0, {}, np.zeros(0, dtype=np.int64))
    order = cand[np.lexsort((cand, d[cand]))][:k]
    dn = d[order]
    if weighted:
        ref = float(np.median(dn))
        ref = ref if ref > 0 else 1.0
        w = 1.0 / (dn + ref)
    else:
        w = np.ones(order.shape[0])
    votes: dict[str, float] = {}
    first: dict[str, int] = {}
    for rank, (i, wi) in enumerate(zip(order.tolist(), w.tolist(), strict=True)):
        lab = str(labels[i])
        votes[lab] = votes.get(lab, 0.0) + wi
        first.setdefault(lab, rank)
    best = min(votes, key=lambda lab: (-votes[lab], first[lab], lab))
    total = sum(votes.values())
    return LabelPrediction(
        best, votes[best] / total if total > 0 else 0.0, votes, order.astype(np.int64)
    )
