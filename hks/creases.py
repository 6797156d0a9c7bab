"""Where a surface folds along a sharp edge (a crease), found clear of the noise.

At a crease (a box's edge, the base and the top of a rib, a sheet-metal
bend) the 24-neighbour PCA plane of a point near the edge leans between the
two faces, and the local Delaunay star projected onto it loses the cosine of
the lean: docs/sharp-features.md measured 14-18 % less area within 2 epsilon
of an edge, and a part with many edges comes out 3-10 % short in total
(block with holes 0.967, ribbed plate 0.905 of the true area); the Euclidean
kernel also sees the other face closer than it is along the surface.  3-D
stars would keep the area, but on a noisy scan 3-D triangles measure the
noise (noisy cube, 0.4 spacings: 1.28 of the true area).  So the crease
rows are found only where a crease stands clear of the noise, and there
``hks.laplacian`` takes the 8-neighbour frame of the point's own face, the
stars of the surface unfolded across the edge
(:func:`hks._local_delaunay.unfolded_star_areas`) and kernel distances over
the fold (:func:`unfolded_distances`); docs/accuracy.md, "Creases".

The test is the two-sided one of the wall detector
(:func:`hks.surface_graph.find_walls`), turned round: a pair of neighbours
lies across a crease when both have a clear plane (8-neighbour PCA,
planarity below ``FLAT_PLANARITY``), their normals differ by more than
``CREASE_ANGLE``, and *each* lies off the other's plane by more than
``NOISE_CLEARANCE`` times the other's own spread along its normal (median
offset of its 8 nearest from its plane) and more than
``CURVATURE_CLEARANCE`` times what the other's own bending predicts at that
distance (largest z / r^2 of its 8 nearest, times d^2).  On a smooth sheet
the offset grows as d^2 / 2R and never clears the bending term; across a
90 degree crease the offset is the other point's distance to the edge,
against a spread and a bending of zero on a clean face.  Noise of 0.4
spacings asks for offsets of about 2.5 spacings at both ends, which no pair
in a 24-point patch has: noisy cubes stay as they were.  A point is on a
crease when it has ``MIN_ACROSS`` such pairs and two of its partners do too
(a lone noise tail has no partners).  Those points are sparse (both ends of
a pair must be clear of the edge by their 8-neighbour radius), so they are
grown along the band where the 24-neighbour plane is not clean, then by
``CREASE_RINGS`` rings of their nearest neighbours.

Deterministic (fixed kNN order, no randomness); on a cloud without a crease
no row is found and the operator is the previous one bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange
from scipy import sparse
from scipy.sparse import csgraph

from . import surface_graph
from .neighbors import LocalFrames

# normals further apart than this are two faces, not one curved sheet
CREASE_ANGLE = math.radians(25.0)
NOISE_CLEARANCE = surface_graph.NOISE_CLEARANCE
FLAT_PLANARITY = surface_graph.FLAT_PLANARITY
MIN_ACROSS = surface_graph.MIN_ACROSS
# ... and more than this many times the offset its own bending predicts at
# that distance (the largest z / r^2 of its 8 nearest, times d^2): a curved
# sheet's offsets grow as d^2, a crease's from a flat face.  With the median
# z / r^2 a torus of 3k points (tube radius 5 spacings) had 15 % of its points
# on "creases", with no bending term 70 %; with the largest, none
CURVATURE_CLEARANCE = 3.0
# the found points grow along the band whose 24-neighbour planarity is above
# this (cube of 8k points: 95-100 % of the points within 2 spacings of an edge, 31 % of
# those at 2-3 spacings), then by this many rings of 8 nearest neighbours
ZONE_PLANARITY = 0.02
CREASE_RINGS = 2
RING_NEIGHBORS = 8


@dataclass(frozen=True)
class Creases:
    """What :func:`find_creases` found.

    Attributes
    ----------
    rows : ndarray of shape (n,) of bool
        Points near a crease (and ``CREASE_RINGS`` rings around them).
    face_frames : LocalFrames
        The 8-neighbour PCA frames (same neighbour lists): near a crease the
        24-neighbour plane leans over the edge, the 8-neighbour one lies on
        the point's own face (or, right on the edge, leans less).
    """

    rows: np.ndarray
    face_frames: LocalFrames

    def frames_on(self, frames: LocalFrames, rows: np.ndarray) -> LocalFrames:
        """``frames`` with the face frames on ``rows``."""
        return surface_graph._merge(frames, self.face_frames, rows)


def find_creases(points: np.ndarray, frames: LocalFrames) -> Creases:
    """Rows near a crease that stands clear of the noise.

    ``frames``: the plain kNN frames of :func:`hks.neighbors.local_frames`
    (their neighbour lists; the normals are refitted on the 8 nearest).
    """
    small = surface_graph._small_frames(points, frames)
    m = surface_graph.SMALL_PCA
    nb = small.neighbors[:, :m]
    z = np.abs(np.einsum("nkj,nj->nk", points[nb] - points[:, None, :], small.normals))
    r2 = np.maximum(small.distances[:, :m] ** 2, 1e-300)
    across = _across_crease_kernel(
        points,
        small.neighbors,
        small.normals,
        small.planarity,
        NOISE_CLEARANCE * np.median(z, axis=1),
        CURVATURE_CLEARANCE * np.max(z / r2, axis=1),
        math.cos(CREASE_ANGLE),
        FLAT_PLANARITY,
    )
    found = across.sum(axis=1) >= MIN_ACROSS
    found &= (across & found[small.neighbors]).sum(axis=1) >= MIN_ACROSS
    rows = _along_the_edges(found, frames, RING_NEIGHBORS)
    ring = small.neighbors[:, :RING_NEIGHBORS]
    for _ in range(CREASE_RINGS):
        rows[ring[rows].ravel()] = True
    return Creases(rows, small)


def _along_the_edges(found: np.ndarray, frames: LocalFrames, k: int) -> np.ndarray:
    """``found`` grown along the band where the kNN plane leans over an edge.

    The pair test fires only where both points are clear of the edge by
    their 8-neighbour radius and within 24 neighbours of each other: 1-2
    spacings from the edge, and sparsely (cube of 8k points: 174 points).
    The points whose 24-neighbour PCA has no clean plane (planarity above
    ``ZONE_PLANARITY``) form a band along every edge; the connected pieces of
    that band (on the k-nearest graph) that hold a found point are taken
    whole.  On a cloud where nothing is found, nothing grows.
    """
    n = found.size
    if not found.any():
        return found.copy()
    zone = found | (frames.planarity > ZONE_PLANARITY)
    nb = frames.neighbors[:, :k]
    r = np.repeat(np.arange(n), k)
    c = nb.ravel()
    keep = zone[r] & zone[c]
    g = sparse.csr_matrix((np.ones(int(keep.sum())), (r[keep], c[keep])), shape=(n, n))
    _, label = csgraph.connected_components(g, directed=True, connection="weak")
    hit = np.zeros(label.max() + 1, dtype=np.bool_)
    hit[label[found]] = True
    return zone & hit[label]


@njit(cache=True, parallel=True)
def _across_crease_kernel(
    points: np.ndarray,
    neighbors: np.ndarray,
    normals: np.ndarray,
    planarity: np.ndarray,
    tau: np.ndarray,
    bend: np.ndarray,
    crease_cos: float,
    flat_planarity: float,
) -> np.ndarray:
    """See :func:`find_creases`; one pass over the kNN pairs."""
    n, k = neighbors.shape
    out = np.zeros((n, k), dtype=np.bool_)
    for i in prange(n):
        if not planarity[i] < flat_planarity:
            continue
        for j in range(k):
            q = neighbors[i, j]
            if not planarity[q] < flat_planarity:
                continue
            c = normals[q, 0] * normals[i, 0] + normals[q, 1] * normals[i, 1]
            c += normals[q, 2] * normals[i, 2]
            if abs(c) >= crease_cos:
                continue
            d0 = points[q, 0] - points[i, 0]
            d1 = points[q, 1] - points[i, 1]
            d2 = points[q, 2] - points[i, 2]
            fwd = abs(d0 * normals[i, 0] + d1 * normals[i, 1] + d2 * normals[i, 2])
            back = abs(d0 * normals[q, 0] + d1 * normals[q, 1] + d2 * normals[q, 2])
            r2 = d0 * d0 + d1 * d1 + d2 * d2
            out[i, j] = (
                fwd > tau[i] and back > tau[q] and fwd > bend[i] * r2 and back > bend[q] * r2
            )
    return out


def unfolded_distances(
    points: np.ndarray, d2: sparse.csr_matrix, normals: np.ndarray, rows: np.ndarray
) -> sparse.csr_matrix:
    """``d2`` (squared distances) with the pairs that touch ``rows`` measured over the fold.

    Across a crease the surface distance between p (at a from the edge) and q
    (at b, on the other face) is longer than the straight line: with a
    turning angle theta between the faces, |p - q|^2 = s^2 + a^2 + b^2 +
    2 a b cos(theta) while unfolded it is s^2 + (a + b)^2.  With each point's
    own face normal, q lies b sin(theta) off p's plane and p a sin(theta) off
    q's, so the difference is 2 h_p h_q / (1 + cos(theta)).  On one face both
    offsets vanish; on a smooth sheet they are d^2 / 2R and the term is
    O(d^4 / R^2), the order of the chord-to-arc difference itself.
    """
    n = points.shape[0]
    r = np.repeat(np.arange(n), np.diff(d2.indptr))
    c = d2.indices
    sel = np.flatnonzero(rows[r] | rows[c])
    if sel.size == 0:
        return d2
    rs, cs = r[sel], c[sel]
    d = points[cs] - points[rs]
    hp = np.abs(np.einsum("ij,ij->i", d, normals[cs]))
    hq = np.abs(np.einsum("ij,ij->i", d, normals[rs]))
    cos = np.abs(np.einsum("ij,ij->i", normals[rs], normals[cs]))
    data = d2.data.copy()
    data[sel] += 2.0 * hp * hq / (1.0 + cos)
    return sparse.csr_matrix((data, d2.indices, d2.indptr), shape=d2.shape)
