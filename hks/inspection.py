"""Inspection: how far each point of a registered scan lies from a reference part.

The reference is either a triangle mesh (a CAD model) or a point cloud (a
"golden" scan, or the points sampled from a model):

* :class:`MeshSurface` -- exact signed distance to the triangle mesh.  The
  faces are first oriented consistently and outwards (:func:`orient_faces`:
  breadth first over the manifold edges, then each connected piece turned so
  that its signed volume is positive), the closest triangle is found through a
  bounding-volume hierarchy (median splits on the longest axis, compiled with
  numba), and the sign comes from the angle-weighted pseudo-normal of the
  closest feature (face, edge or vertex: Baerentzen & Aanaes 2005), which is
  right everywhere, edges and corners included, unlike the closest face's own
  normal.
* :class:`PointSurface` -- signed distance to the *fitted local surface* of the
  reference points: a quadric ``h = a u^2 + b uv + c v^2 + d u + e v + f``
  least-squares fitted in the tangent frame of the nearest reference point to
  its ``k`` nearest neighbours whose normals agree with its own (so the fit stays
  on one side of a sharp edge), the distance taken along that surface's normal,
  the sign by the reference's outward normals (:func:`hks.normals.oriented_normals`).
  A plane would be biased by ``kappa r^2 / 2`` on curved faces (the fillets).

:func:`refine_pose` polishes a rigid pose by trimmed point-to-plane ICP on a
subsample of the scan (the best ``REGISTRATION_KEEP`` of the pairs, so that a
defect does not pull the part onto itself).  :func:`summarize` turns the
per-point signed deviations into RMS, p95, max, the fraction within a
tolerance, and :func:`deviation_regions`: connected components of the
out-of-tolerance points (same sign) on a kNN graph of the scan, largest area
first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .errors import InvalidCloudError
from .registration import REGISTRATION_KEEP, _icp

#: neighbours of the local quadric fit of a point reference
SURFACE_NEIGHBORS = 16
#: a neighbour joins the fit when its normal is within this angle of the nearest's
SURFACE_NORMAL_AGREEMENT = math.cos(math.radians(35.0))
#: scan points used by :func:`refine_pose`
REFINE_POINTS = 4000
#: regions with fewer points are counted, not listed (single noise spikes)
MIN_REGION_POINTS = 4
_LEAF = 4


# --- triangle meshes ------------------------------------------------------------------


def orient_faces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The faces with a consistent, outward orientation, shape (f, 3), int64.

    Neighbouring faces (sharing an edge with exactly two faces) are made to
    traverse it in opposite directions, breadth first from the lowest face of
    each connected piece; then each piece whose signed volume (about its own
    centroid) is negative is turned over.  An orientable closed surface comes
    out exactly outward; for an open one the sign follows the larger side.
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.ascontiguousarray(faces, dtype=np.int64)
    nf = F.shape[0]
    if nf == 0:
        return F.copy()
    u = F.reshape(-1)
    v = np.roll(F, -1, axis=1).reshape(-1)
    lo, hi = np.minimum(u, v), np.maximum(u, v)
    key = lo * (int(V.shape[0]) + 1) + hi
    order = np.argsort(key, kind="stable")
    ks = key[order]
    # manifold edges: exactly two half-edges with this key
    start = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    count = np.diff(np.r_[start, ks.shape[0]])
    pair = start[count == 2]
    h1, h2 = order[pair], order[pair + 1]
    f1, f2 = h1 // 3, h2 // 3
    same_dir = (u[h1] < v[h1]) == (u[h2] < v[h2])  # consistent faces traverse it oppositely
    keep = f1 != f2
    f1, f2, same_dir = f1[keep], f2[keep], same_dir[keep]
    rows = np.r_[f1, f2]
    cols = np.r_[f2, f1]
    rel = np.r_[same_dir, same_dir].astype(np.int8)
    o = np.lexsort((cols, rows))
    rows, cols, rel = rows[o], cols[o], rel[o]
    indptr = np.zeros(nf + 1, dtype=np.int64)
    np.add.at(indptr, rows + 1, 1)
    indptr = np.cumsum(indptr)
    flip, comp = _orient_bfs(indptr, cols.astype(np.int64), rel, nf)
    out = F.copy()
    out[flip] = out[flip][:, ::-1]
    a, b, c = V[out[:, 0]], V[out[:, 1]], V[out[:, 2]]
    n_comp = int(comp.max()) + 1
    centre = np.zeros((n_comp, 3))
    np.add.at(centre, comp, (a + b + c) / 3.0)
    centre /= np.bincount(comp, minlength=n_comp)[:, None]
    oc = centre[comp]
    vol = np.einsum("ij,ij->i", a - oc, np.cross(b - oc, c - oc))
    turn = np.bincount(comp, weights=vol, minlength=n_comp) < 0
    out[turn[comp]] = out[turn[comp]][:, ::-1]
    return out


@njit(cache=True)
def _orient_bfs(
    indptr: np.ndarray, nbr: np.ndarray, rel: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray]:
    flip = np.zeros(n, dtype=np.bool_)
    comp = np.full(n, -1, dtype=np.int64)
    queue = np.empty(n, dtype=np.int64)
    c = 0
    for s in range(n):
        if comp[s] >= 0:
            continue
        comp[s] = c
        head, tail = 0, 1
        queue[0] = s
        while head < tail:
            f = queue[head]
            head += 1
            for j in range(indptr[f], indptr[f + 1]):
                g = nbr[j]
                if comp[g] < 0:
                    comp[g] = c
                    flip[g] = flip[f] != (rel[j] != 0)
                    queue[tail] = g
                    tail += 1
        c += 1
    return flip, comp


class MeshSurface:
    """A triangle mesh, prepared for signed-distance queries (see the module doc).

    Parameters
    ----------
    vertices : ndarray of shape (v, 3)
    faces : ndarray of shape (f, 3)
        Vertex indices; any orientation (they are re-oriented); faces of zero
        area are ignored.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        V = np.ascontiguousarray(vertices, dtype=np.float64)
        F = np.asarray(faces, dtype=np.int64)
        if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
            raise InvalidCloudError("a mesh needs (v, 3) vertices and (f, 3) faces")
        if F.size and (F.min() < 0 or F.max() >= V.shape[0]):
            raise InvalidCloudError("mesh faces refer to vertices that do not exist")
        if not np.isfinite(V).all():
            raise InvalidCloudError("mesh vertices contain NaN or Inf")
        cross = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
        area2 = np.linalg.norm(cross, axis=1)
        F = F[area2 > 1e-14 * max(float(area2.max(initial=0.0)), 1e-300)]
        if F.shape[0] == 0:
            raise InvalidCloudError("the mesh has no face of non-zero area")
        F = np.ascontiguousarray(orient_faces(V, F))
        self.vertices, self.faces = V, F
        a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        fn = np.cross(b - a, c - a)
        self.area = float(0.5 * np.linalg.norm(fn, axis=1).sum())
        fn /= np.linalg.norm(fn, axis=1, keepdims=True)
        self.face_normals = np.ascontiguousarray(fn)
        # angle-weighted vertex pseudo-normals
        vn = np.zeros_like(V)
        for i in range(3):
            p, q, r = V[F[:, i]], V[F[:, (i + 1) % 3]], V[F[:, (i + 2) % 3]]
            e1, e2 = q - p, r - p
            cosang = np.einsum("ij,ij->i", e1, e2) / (
                np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
            )
            ang = np.arccos(np.clip(cosang, -1.0, 1.0))
            np.add.at(vn, F[:, i], fn * ang[:, None])
        self.vertex_normals = np.ascontiguousarray(vn)
        # edge pseudo-normals: the sum of the adjacent faces' normals; edge e of a
        # face runs from its corner e to corner e + 1 (AB, BC, CA)
        u = F.reshape(-1)
        w = np.roll(F, -1, axis=1).reshape(-1)
        key = np.minimum(u, w) * (V.shape[0] + 1) + np.maximum(u, w)
        _, edge_of = np.unique(key, return_inverse=True)
        edge_of = edge_of.reshape(-1)
        en = np.zeros((int(edge_of.max()) + 1, 3))
        np.add.at(en, edge_of, np.repeat(fn, 3, axis=0))
        self.edge_normals = np.ascontiguousarray(en)
        self.face_edges = np.ascontiguousarray(edge_of.reshape(-1, 3))
        lo = np.minimum(np.minimum(a, b), c)
        hi = np.maximum(np.maximum(a, b), c)
        cent = (a + b + c) / 3.0
        self._bvh = _build_bvh(lo, hi, cent, _LEAF)

    def signed_distance(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance of each point (positive outside), shape (n,), and the
        closest point on the mesh of each, shape (n, 3)."""
        P = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        order, nlo, nhi, left, right, start, count = self._bvh
        return _mesh_query(
            P,
            self.vertices,
            self.faces,
            order,
            nlo,
            nhi,
            left,
            right,
            start,
            count,
            self.face_normals,
            self.edge_normals,
            self.vertex_normals,
            self.face_edges,
        )


def mesh_signed_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Signed distance (positive outside) of each point to a triangle mesh, shape (n,)."""
    return MeshSurface(vertices, faces).signed_distance(points)[0]


@njit(cache=True)
def _build_bvh(
    lo: np.ndarray, hi: np.ndarray, cent: np.ndarray, leaf: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    nf = cent.shape[0]
    order = np.arange(nf)
    cap = 2 * nf + 1
    nlo = np.empty((cap, 3))
    nhi = np.empty((cap, 3))
    left = np.full(cap, -1, dtype=np.int64)
    right = np.full(cap, -1, dtype=np.int64)
    start = np.zeros(cap, dtype=np.int64)
    count = np.zeros(cap, dtype=np.int64)
    st_node = np.empty(256, dtype=np.int64)
    st_s = np.empty(256, dtype=np.int64)
    st_e = np.empty(256, dtype=np.int64)
    st_node[0], st_s[0], st_e[0] = 0, 0, nf
    sp, n_nodes = 1, 1
    while sp > 0:
        sp -= 1
        node, s, e = st_node[sp], st_s[sp], st_e[sp]
        cmin = np.full(3, np.inf)
        cmax = np.full(3, -np.inf)
        for d in range(3):
            nlo[node, d] = np.inf
            nhi[node, d] = -np.inf
        for j in range(s, e):
            f = order[j]
            for d in range(3):
                nlo[node, d] = min(nlo[node, d], lo[f, d])
                nhi[node, d] = max(nhi[node, d], hi[f, d])
                cmin[d] = min(cmin[d], cent[f, d])
                cmax[d] = max(cmax[d], cent[f, d])
        start[node], count[node] = s, e - s
        if e - s <= leaf:
            continue
        axis = int(np.argmax(cmax - cmin))
        sub = order[s:e].copy()
        keys = np.empty(e - s)
        for j in range(e - s):
            keys[j] = cent[sub[j], axis]
        o = np.argsort(keys, kind="mergesort")
        for j in range(e - s):
            order[s + j] = sub[o[j]]
        m = (s + e) // 2
        left[node], right[node] = n_nodes, n_nodes + 1
        st_node[sp], st_s[sp], st_e[sp] = n_nodes, s, m
        st_node[sp + 1], st_s[sp + 1], st_e[sp + 1] = n_nodes + 1, m, e
        sp += 2
        n_nodes += 2
    return (
        order,
        nlo[:n_nodes].copy(),
        nhi[:n_nodes].copy(),
        left[:n_nodes].copy(),
        right[:n_nodes].copy(),
        start[:n_nodes].copy(),
        count[:n_nodes].copy(),
    )


@njit(cache=True, inline="always")
def _box_d2(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    s = 0.0
    for d in range(3):
        if p[d] < lo[d]:
            s += (lo[d] - p[d]) ** 2
        elif p[d] > hi[d]:
            s += (p[d] - hi[d]) ** 2
    return s


@njit(cache=True)
def _closest_on_triangle(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray, out: np.ndarray
) -> int:
    """Closest point of triangle abc to p (into ``out``) and its feature:
    0, 1, 2 = vertex a, b, c; 3, 4, 5 = edge ab, bc, ca; 6 = the face
    (Ericson, Real-Time Collision Detection, 5.1.5)."""
    ab0, ab1, ab2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    ac0, ac1, ac2 = c[0] - a[0], c[1] - a[1], c[2] - a[2]
    ap0, ap1, ap2 = p[0] - a[0], p[1] - a[1], p[2] - a[2]
    d1 = ab0 * ap0 + ab1 * ap1 + ab2 * ap2
    d2 = ac0 * ap0 + ac1 * ap1 + ac2 * ap2
    if d1 <= 0.0 and d2 <= 0.0:
        out[0], out[1], out[2] = a[0], a[1], a[2]
        return 0
    bp0, bp1, bp2 = p[0] - b[0], p[1] - b[1], p[2] - b[2]
    d3 = ab0 * bp0 + ab1 * bp1 + ab2 * bp2
    d4 = ac0 * bp0 + ac1 * bp1 + ac2 * bp2
    if d3 >= 0.0 and d4 <= d3:
        out[0], out[1], out[2] = b[0], b[1], b[2]
        return 1
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        den = d1 - d3
        v = d1 / den if den != 0.0 else 0.0
        out[0], out[1], out[2] = a[0] + v * ab0, a[1] + v * ab1, a[2] + v * ab2
        return 3
    cp0, cp1, cp2 = p[0] - c[0], p[1] - c[1], p[2] - c[2]
    d5 = ab0 * cp0 + ab1 * cp1 + ab2 * cp2
    d6 = ac0 * cp0 + ac1 * cp1 + ac2 * cp2
    if d6 >= 0.0 and d5 <= d6:
        out[0], out[1], out[2] = c[0], c[1], c[2]
        return 2
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        den = d2 - d6
        w = d2 / den if den != 0.0 else 0.0
        out[0], out[1], out[2] = a[0] + w * ac0, a[1] + w * ac1, a[2] + w * ac2
        return 5
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        den = (d4 - d3) + (d5 - d6)
        w = (d4 - d3) / den if den != 0.0 else 0.0
        out[0] = b[0] + w * (c[0] - b[0])
        out[1] = b[1] + w * (c[1] - b[1])
        out[2] = b[2] + w * (c[2] - b[2])
        return 4
    den = va + vb + vc
    inv = 1.0 / den if den != 0.0 else 0.0
    v = vb * inv
    w = vc * inv
    out[0] = a[0] + ab0 * v + ac0 * w
    out[1] = a[1] + ab1 * v + ac1 * w
    out[2] = a[2] + ab2 * v + ac2 * w
    return 6


@njit(cache=True, parallel=True)
def _mesh_query(
    P: np.ndarray,
    V: np.ndarray,
    F: np.ndarray,
    order: np.ndarray,
    nlo: np.ndarray,
    nhi: np.ndarray,
    left: np.ndarray,
    right: np.ndarray,
    start: np.ndarray,
    count: np.ndarray,
    fn: np.ndarray,
    en: np.ndarray,
    vn: np.ndarray,
    fe: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    n = P.shape[0]
    dist = np.empty(n)
    closest = np.empty((n, 3))
    for i in prange(n):
        p = P[i]
        stack = np.empty(128, dtype=np.int64)
        tmp = np.empty(3)
        stack[0] = 0
        sp = 1
        best = np.inf
        bf, br = -1, -1
        b0 = b1 = b2 = 0.0
        while sp > 0:
            sp -= 1
            nd = stack[sp]
            if _box_d2(p, nlo[nd], nhi[nd]) >= best:
                continue
            if left[nd] < 0:
                for j in range(start[nd], start[nd] + count[nd]):
                    f = order[j]
                    reg = _closest_on_triangle(p, V[F[f, 0]], V[F[f, 1]], V[F[f, 2]], tmp)
                    d2 = (p[0] - tmp[0]) ** 2 + (p[1] - tmp[1]) ** 2 + (p[2] - tmp[2]) ** 2
                    if d2 < best:
                        best, bf, br = d2, f, reg
                        b0, b1, b2 = tmp[0], tmp[1], tmp[2]
            else:
                lc, rc = left[nd], right[nd]
                dl = _box_d2(p, nlo[lc], nhi[lc])
                dr = _box_d2(p, nlo[rc], nhi[rc])
                near, far, dn, dfar = lc, rc, dl, dr
                if dr < dl:
                    near, far, dn, dfar = rc, lc, dr, dl
                if dfar < best:
                    stack[sp] = far
                    sp += 1
                if dn < best:
                    stack[sp] = near
                    sp += 1
        if br <= 2:
            nrm = vn[F[bf, br]]
        elif br <= 5:
            nrm = en[fe[bf, br - 3]]
        else:
            nrm = fn[bf]
        s = (p[0] - b0) * nrm[0] + (p[1] - b1) * nrm[1] + (p[2] - b2) * nrm[2]
        d = math.sqrt(best)
        dist[i] = -d if s < 0.0 else d
        closest[i, 0], closest[i, 1], closest[i, 2] = b0, b1, b2
    return dist, closest


# --- point references -----------------------------------------------------------------


class PointSurface:
    """A reference point cloud with outward normals, for signed distances to its
    fitted local surface (see the module doc).

    Parameters
    ----------
    points : ndarray of shape (m, 3)
    normals : ndarray of shape (m, 3)
        Consistently oriented, outward (``hks.normals.oriented_normals``).
    k : int
        Neighbours of each local fit.
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray, *, k: int = SURFACE_NEIGHBORS):
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        normals = np.asarray(normals, dtype=np.float64)
        if self.points.shape != normals.shape or self.points.shape[0] < 7:
            raise InvalidCloudError("a point reference needs >= 7 points and a normal each")
        self.k = int(min(k, self.points.shape[0]))
        self.tree = cKDTree(self.points)
        self.normals = np.ascontiguousarray(normals)

    def signed_distance(self, points: np.ndarray, *, chunk: int = 65536) -> np.ndarray:
        """Signed distance (positive outside) of each point, shape (n,)."""
        X = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.empty(X.shape[0])
        for i in range(0, X.shape[0], chunk):
            out[i : i + chunk] = self._chunk(X[i : i + chunk])
        return out

    def _chunk(self, X: np.ndarray) -> np.ndarray:
        dist, nb = self.tree.query(X, k=self.k, workers=-1)
        nb = np.ascontiguousarray(nb.reshape(X.shape[0], -1), dtype=np.int64)
        d0 = np.ascontiguousarray(dist.reshape(X.shape[0], -1)[:, 0])
        return _quadric_distance(
            np.ascontiguousarray(X), self.points, self.normals, nb, d0, SURFACE_NORMAL_AGREEMENT
        )


@njit(cache=True, parallel=True)
def _quadric_distance(
    X: np.ndarray, P: np.ndarray, N: np.ndarray, nb: np.ndarray, d0: np.ndarray, agreement: float
) -> np.ndarray:
    """Signed distance of each X[i] to the quadric fitted to its neighbours ``nb[i]``
    (see :class:`PointSurface`); ``d0``: the distance to the nearest one."""
    m, k = nb.shape
    out = np.empty(m)
    for i in prange(m):
        A = np.zeros((6, 6))
        rhs = np.zeros(6)
        row = np.empty(6)
        us = np.empty(k)
        vs = np.empty(k)
        hs = np.empty(k)
        w = np.empty(k)
        j0 = nb[i, 0]
        n0x, n0y, n0z = N[j0, 0], N[j0, 1], N[j0, 2]
        # the fit's points: neighbours whose normal agrees with the nearest one's;
        # too few for a quadric (6 unknowns): all of them
        cnt = 0
        for j in range(k):
            q = nb[i, j]
            ok = N[q, 0] * n0x + N[q, 1] * n0y + N[q, 2] * n0z >= agreement
            w[j] = 1.0 if ok else 0.0
            cnt += 1 if ok else 0
        if cnt < 7:
            for j in range(k):
                w[j] = 1.0
            cnt = k
        cx = cy = cz = 0.0
        for j in range(k):
            q = nb[i, j]
            cx += w[j] * P[q, 0]
            cy += w[j] * P[q, 1]
            cz += w[j] * P[q, 2]
        cx /= cnt
        cy /= cnt
        cz /= cnt
        # tangent basis: e1 = n0 x helper, e2 = n0 x e1
        if abs(n0x) < 0.9:
            hx, hy, hz = 1.0, 0.0, 0.0
        else:
            hx, hy, hz = 0.0, 1.0, 0.0
        e1x = n0y * hz - n0z * hy
        e1y = n0z * hx - n0x * hz
        e1z = n0x * hy - n0y * hx
        ln = math.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
        e1x /= ln
        e1y /= ln
        e1z /= ln
        e2x = n0y * e1z - n0z * e1y
        e2y = n0z * e1x - n0x * e1z
        e2z = n0x * e1y - n0y * e1x
        s2 = 0.0
        reach2 = 0.0
        for j in range(k):
            q = nb[i, j]
            qx, qy, qz = P[q, 0] - cx, P[q, 1] - cy, P[q, 2] - cz
            us[j] = qx * e1x + qy * e1y + qz * e1z
            vs[j] = qx * e2x + qy * e2y + qz * e2z
            hs[j] = qx * n0x + qy * n0y + qz * n0z
            r2 = us[j] * us[j] + vs[j] * vs[j]
            s2 += w[j] * r2
            if w[j] > 0 and r2 > reach2:
                reach2 = r2
        scale = math.sqrt(s2 / cnt) + 1e-300
        for j in range(k):
            if w[j] == 0.0:
                continue
            u, v = us[j] / scale, vs[j] / scale
            row[0], row[1], row[2], row[3], row[4], row[5] = u * u, u * v, v * v, u, v, 1.0
            for a in range(6):
                rhs[a] += row[a] * hs[j]
                for b in range(6):
                    A[a, b] += row[a] * row[b]
        tr = 0.0
        for a in range(6):
            tr += A[a, a]
        # a little ridge on the curvature terms: an ill-posed fit (neighbours on a
        # line) degrades to the plane instead of oscillating
        for a in range(3):
            A[a, a] += 1e-3 * tr / 6.0
        # Gaussian elimination with partial pivoting (6 x 6)
        for c in range(6):
            p = c
            for r in range(c + 1, 6):
                if abs(A[r, c]) > abs(A[p, c]):
                    p = r
            if p != c:
                for b in range(6):
                    A[c, b], A[p, b] = A[p, b], A[c, b]
                rhs[c], rhs[p] = rhs[p], rhs[c]
            piv = A[c, c]
            if piv == 0.0:
                continue
            for r in range(c + 1, 6):
                f = A[r, c] / piv
                if f != 0.0:
                    for b in range(c, 6):
                        A[r, b] -= f * A[c, b]
                    rhs[r] -= f * rhs[c]
        coef = np.zeros(6)
        for c in range(5, -1, -1):
            s = rhs[c]
            for b in range(c + 1, 6):
                s -= A[c, b] * coef[b]
            coef[c] = s / A[c, c] if A[c, c] != 0.0 else 0.0
        xx, xy, xz = X[i, 0] - cx, X[i, 1] - cy, X[i, 2] - cz
        xu = (xx * e1x + xy * e1y + xz * e1z) / scale
        xv = (xx * e2x + xy * e2y + xz * e2z) / scale
        xh = xx * n0x + xy * n0y + xz * n0z
        a0, b0, c0, d0_, e0, f0 = coef[0], coef[1], coef[2], coef[3], coef[4], coef[5]
        fval = a0 * xu * xu + b0 * xu * xv + c0 * xv * xv + d0_ * xu + e0 * xv + f0
        gu = (2 * a0 * xu + b0 * xv + d0_) / scale
        gv = (b0 * xu + 2 * c0 * xv + e0) / scale
        dev = (xh - fval) / math.sqrt(1.0 + gu * gu + gv * gv)
        # beyond the fitted patch (a hole or edge of the reference) the quadric
        # extrapolates: the distance to the nearest point, with the fit's sign
        if math.hypot(xu * scale, xv * scale) > 1.5 * math.sqrt(reach2):
            dev = math.copysign(d0[i], dev)
        out[i] = dev
    return out


# --- pose -------------------------------------------------------------------------------


def refine_pose(
    scan: np.ndarray,
    reference: np.ndarray,
    reference_normals: np.ndarray,
    rotation: np.ndarray,
    translation: np.ndarray,
    *,
    gate: float,
    iterations: int = 40,
    sample: int = REFINE_POINTS,
    tree: cKDTree | None = None,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Trimmed point-to-plane ICP of (a deterministic subsample of) the scan onto
    the reference from the pose ``x_ref = R x_scan + t``.

    Returns the refined ``(R, t)`` and the trimmed RMS residual (the best
    ``REGISTRATION_KEEP`` of the points, in the clouds' units).  ``gate``: a
    point farther than this from the reference counts as ``gate``.
    """
    S = np.asarray(scan, dtype=np.float64)
    if S.shape[0] > sample:
        pick = np.sort(np.random.default_rng(0).choice(S.shape[0], sample, replace=False))
        S = S[pick]
    ref = np.asarray(reference, dtype=np.float64)
    tree = tree or cKDTree(ref)
    R, t, err = _icp(
        S, ref, tree, np.asarray(reference_normals), rotation, translation, gate, iterations
    )
    kept = np.sort(err)[: max(1, int(REGISTRATION_KEEP * err.shape[0]))]
    return R, t, float(np.sqrt(np.mean(kept**2)))


# --- summary and regions -------------------------------------------------------------------


@dataclass(frozen=True)
class Region:
    """A connected region of scan points out of tolerance on the same side.

    ``centre``: area-weighted mean position; ``peak``: the point of largest
    deviation; ``area``: the sum of the points' areas (or their count without
    areas); ``mean_deviation`` / ``max_deviation``: signed (``max`` = the one of
    largest magnitude).  ``points``: indices into the scan.
    """

    points: np.ndarray
    centre: np.ndarray
    peak: np.ndarray
    area: float
    mean_deviation: float
    max_deviation: float


@dataclass(frozen=True)
class Inspection:
    """Deviation statistics of a scan against a reference at one tolerance."""

    tolerance: float
    n_points: int
    rms: float
    mean: float
    p95: float  # of |deviation|
    max: float  # of |deviation|
    within_tolerance: float  # fraction of the points with |deviation| <= tolerance
    regions: list[Region]
    n_regions: int  # regions of at least MIN_REGION_POINTS points (all, not only those listed)
    isolated_points: int  # out-of-tolerance points in smaller regions


def deviation_regions(
    points: np.ndarray,
    deviation: np.ndarray,
    tolerance: float,
    neighbors: np.ndarray,
    *,
    areas: np.ndarray | None = None,
) -> tuple[list[Region], int]:
    """Out-of-tolerance regions, largest area first, and the out-of-tolerance
    points left in regions under ``MIN_REGION_POINTS`` points.

    Two out-of-tolerance points are connected when one is among the other's
    ``neighbors`` (the scan's kNN graph, shape (n, k)) and they deviate to the
    same side.
    """
    P = np.asarray(points, dtype=np.float64)
    dev = np.asarray(deviation, dtype=np.float64)
    n = P.shape[0]
    side = np.where(dev > tolerance, 1, np.where(dev < -tolerance, -1, 0))
    out = np.flatnonzero(side != 0)
    if out.size == 0:
        return [], 0
    nb = np.asarray(neighbors, dtype=np.int64)
    rows = np.repeat(np.arange(n, dtype=np.int64), nb.shape[1])
    cols = nb.ravel()
    link = (side[rows] != 0) & (side[rows] == side[cols])
    g = sparse.coo_matrix(
        (np.ones(int(link.sum()), dtype=np.int8), (rows[link], cols[link])), shape=(n, n)
    )
    _, label = connected_components(g, directed=False)
    lab = label[out]
    w = np.ones(n) if areas is None else np.asarray(areas, dtype=np.float64)
    uniq, first, inv, size = np.unique(
        lab, return_index=True, return_inverse=True, return_counts=True
    )
    del uniq, first
    regions: list[Region] = []
    isolated = 0
    groups = np.argsort(inv, kind="stable")
    bounds = np.r_[0, np.cumsum(size)]
    for r in range(size.shape[0]):
        idx = out[groups[bounds[r] : bounds[r + 1]]]
        if idx.size < MIN_REGION_POINTS:
            isolated += int(idx.size)
            continue
        wi = w[idx]
        a = float(wi.sum())
        d = dev[idx]
        k = int(np.argmax(np.abs(d)))
        regions.append(
            Region(
                points=idx,
                centre=(P[idx] * wi[:, None]).sum(axis=0) / (a if a > 0 else 1.0),
                peak=P[idx[k]].copy(),
                area=a,
                mean_deviation=float(np.average(d, weights=wi) if a > 0 else d.mean()),
                max_deviation=float(d[k]),
            )
        )
    regions.sort(key=lambda g: (-g.area, -g.points.size, int(g.points[0])))
    return regions, isolated


def summarize(
    points: np.ndarray,
    deviation: np.ndarray,
    tolerance: float,
    neighbors: np.ndarray,
    *,
    areas: np.ndarray | None = None,
) -> Inspection:
    """RMS, mean, p95 and max of ``|deviation|``, the fraction within
    ``tolerance`` and the out-of-tolerance regions of a posed scan."""
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise ValueError("tolerance must be positive and finite")
    dev = np.asarray(deviation, dtype=np.float64)
    ad = np.abs(dev)
    regions, isolated = deviation_regions(points, dev, tolerance, neighbors, areas=areas)
    return Inspection(
        tolerance=float(tolerance),
        n_points=int(dev.shape[0]),
        rms=float(np.sqrt(np.mean(dev * dev))),
        mean=float(dev.mean()),
        p95=float(np.percentile(ad, 95)),
        max=float(ad.max()),
        within_tolerance=float(np.mean(ad <= tolerance)),
        regions=regions,
        n_regions=len(regions),
        isolated_points=isolated,
    )
