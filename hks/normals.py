"""Consistently oriented surface normals of a point cloud.

PCA gives each point an unoriented normal (``hks.neighbors.local_frames``).
Shading a picture only needs them turned towards the camera, but a *signed*
distance to a cloud (``hks.inspection``) needs them to agree, pointing out of
the part.  :func:`oriented_normals` propagates one orientation along the
minimum spanning tree of the kNN graph weighted by ``1 - |n_i . n_j|`` (Hoppe
et al. 1992: across flat regions first, where a sign flip is unambiguous), then
turns each connected piece so that ``sum n . (p - centroid)`` is positive:
for a closed surface that sum is three times the enclosed volume, so this is
"outward"; for an open patch (a single-view scan) it points away from the
side the patch curves around, which is outward for the convex-ish views a
scanner sees.  Deterministic: same points, same normals.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy import sparse
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from .neighbors import local_frames

#: neighbours of the PCA fit and of the orientation graph
NORMAL_NEIGHBORS = 12


def oriented_normals(
    points: np.ndarray, *, k: int = NORMAL_NEIGHBORS, tree: cKDTree | None = None
) -> np.ndarray:
    """Unit normals, shape (n, 3), oriented consistently and outwards (see module doc).

    Parameters
    ----------
    points : ndarray of shape (n, 3)
        At least ``k + 1`` points (``hks.errors.TooFewPointsError`` otherwise).
    k : int
        Neighbours of each point's PCA plane and of the orientation graph.
    tree : cKDTree, optional
        A tree over ``points``, if the caller has one.
    """
    pts = np.asarray(points, dtype=np.float64)
    k = int(min(k, max(pts.shape[0] - 1, 1)))
    frames = local_frames(pts, k, tree)
    normals = np.array(frames.normals, dtype=np.float64)
    n = pts.shape[0]
    nb = frames.neighbors
    rows = np.repeat(np.arange(n, dtype=np.int64), nb.shape[1])
    cols = nb.ravel()
    align = np.abs(np.einsum("ij,ij->i", normals[rows], normals[cols]))
    # strictly positive weights: a zero would be dropped from the sparse graph
    w = 1.0 - align + 1e-6
    graph = sparse.coo_matrix((w, (rows, cols)), shape=(n, n)).tocsr()
    graph = graph.maximum(graph.T)
    tree_graph = minimum_spanning_tree(graph)
    tree_graph = tree_graph.maximum(tree_graph.T).tocsr()
    n_comp, comp = connected_components(tree_graph, directed=False)
    flip = np.zeros(n, dtype=np.bool_)
    for c in range(n_comp):
        root = int(np.flatnonzero(comp == c)[0])
        order, pred = breadth_first_order(tree_graph, root, directed=False)
        _propagate(normals, order.astype(np.int64), pred.astype(np.int64), flip)
    normals[flip] *= -1.0
    for c in range(n_comp):
        members = comp == c
        p = pts[members]
        s = float(np.einsum("ij,ij->", normals[members], p - p.mean(axis=0)))
        if s < 0:
            normals[members] *= -1.0
    return normals


@njit(cache=True)
def _propagate(normals: np.ndarray, order: np.ndarray, pred: np.ndarray, flip: np.ndarray) -> None:
    """Breadth-first: each point takes the sign that agrees with its tree parent's."""
    for i in order[1:]:
        p = pred[i]
        dot = normals[i, 0] * normals[p, 0] + normals[i, 1] * normals[p, 1]
        dot += normals[i, 2] * normals[p, 2]
        # the parent's final sign is flip[p]; ours must make the product positive
        flip[i] = (dot < 0.0) != flip[p]
