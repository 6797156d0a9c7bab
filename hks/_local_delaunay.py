"""Compiled kernels for the local Delaunay triangulations of the PCL.

The PCL needs, around each point, the Delaunay triangulation of its neighbours
projected onto the tangent plane, and from it the area of the triangles adjacent
to a vertex (its *star*).  Building a full triangulation per point with
``scipy.spatial.Delaunay`` costs a Python call per point; instead we use the
classical inversion trick: under the inversion x -> x / |x|^2 centred at a
vertex c, circles through c become lines, so the Delaunay neighbours of c are
exactly the vertices of the convex hull of the inverted points, in angular
order.  The star of c is then a fan of triangles (c, a, b) over consecutive
hull vertices.  When c lies on the boundary of the patch (the origin is itself
a hull vertex) the fan is open and c is flagged.

That makes the star of one vertex an O(m log m) convex hull of m points,
which numba compiles to a tight loop.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, inline="always")
def _cross(ox: float, oy: float, ax: float, ay: float, bx: float, by: float) -> float:
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


@njit(cache=True)
def star_area_2d(
    u: np.ndarray, v: np.ndarray, w: np.ndarray, c: int, work: np.ndarray, lift: bool
) -> tuple[float, bool, float]:
    """Area of the star of vertex ``c`` in the Delaunay triangulation of (u, v).

    Parameters
    ----------
    u, v : ndarray of shape (m,)
        Planar coordinates of the patch.
    w : ndarray of shape (m,)
        Offsets along the normal.  The connectivity is the planar Delaunay of
        (u, v); each triangle's area is measured on (u, v, w), i.e. in 3-D, so a
        star that folds over a crease keeps its true area (its projection
        loses the cosine of the fold).  Used only when ``lift``: elsewhere the
        planar area, bit for bit as before (on a smooth sheet the two differ by
        O(r^2 kappa^2), a small upward bias).
    c : int
        Index of the centre vertex.
    work : ndarray of shape (m + 1, 3)
        Scratch space (avoids an allocation per call).

    Returns
    -------
    area : float
        Total area of the triangles incident to ``c``.
    boundary : bool
        True when ``c`` is on the convex hull of the patch (open fan).
    reach : float
        Largest circumcircle diameter of the fan's triangles: the star is
        certain only if every point farther than ``reach`` from ``c`` was in the
        patch (an empty circumcircle is what makes a triangle Delaunay).
    """
    m = u.shape[0]
    cu = u[c]
    cv = v[c]
    # inverted coordinates, column 2 keeps the original index (-1 = the centre)
    n = 0
    for j in range(m):
        if j == c:
            continue
        du = u[j] - cu
        dv = v[j] - cv
        r2 = du * du + dv * dv
        if r2 <= 1e-300:
            continue
        work[n, 0] = du / r2
        work[n, 1] = dv / r2
        work[n, 2] = j
        n += 1
    work[n, 0] = 0.0
    work[n, 1] = 0.0
    work[n, 2] = -1.0
    n += 1
    if n < 3:
        return 0.0, True, np.inf
    # Andrew's monotone chain on the inverted points (+ origin)
    # sort by x, then by y among equal x (lexicographic order for the chain)
    order = np.argsort(work[:n, 0], kind="mergesort")
    xs = work[:n, 0][order]
    ys = work[:n, 1][order]
    ids = work[:n, 2][order]
    i = 0
    while i < n:
        j = i + 1
        while j < n and xs[j] == xs[i]:
            j += 1
        if j - i > 1:
            sub = np.argsort(ys[i:j], kind="mergesort")
            xs[i:j] = xs[i:j][sub]
            ys[i:j] = ys[i:j][sub]
            ids[i:j] = ids[i:j][sub]
        i = j
    hull = np.empty(2 * n + 1, dtype=np.int64)
    h = 0
    for i in range(n):
        while (
            h >= 2
            and _cross(
                xs[hull[h - 2]], ys[hull[h - 2]], xs[hull[h - 1]], ys[hull[h - 1]], xs[i], ys[i]
            )
            <= 0.0
        ):
            h -= 1
        hull[h] = i
        h += 1
    lower = h + 1
    for i in range(n - 2, -1, -1):
        while (
            h >= lower
            and _cross(
                xs[hull[h - 2]], ys[hull[h - 2]], xs[hull[h - 1]], ys[hull[h - 1]], xs[i], ys[i]
            )
            <= 0.0
        ):
            h -= 1
        hull[h] = i
        h += 1
    h -= 1  # the last point repeats the first
    area = 0.0
    boundary = False
    reach = 0.0
    for a in range(h):
        ia = ids[hull[a]]
        ib = ids[hull[(a + 1) % h]]
        if ia < 0 or ib < 0:
            boundary = True
            continue
        ja = int(ia)
        jb = int(ib)
        au = u[ja] - cu
        av = v[ja] - cv
        aw = w[ja] - w[c]
        bu = u[jb] - cu
        bv = v[jb] - cv
        bw = w[jb] - w[c]
        tri = 0.5 * abs(au * bv - av * bu)
        if lift:
            area += 0.5 * np.sqrt(
                (av * bw - aw * bv) ** 2 + (aw * bu - au * bw) ** 2 + (au * bv - av * bu) ** 2
            )
        else:
            area += tri
        # circumdiameter 2R = |a| |b| |a - b| / (2 * area)
        la = np.sqrt(au * au + av * av)
        lb = np.sqrt(bu * bu + bv * bv)
        lab = np.sqrt((au - bu) ** 2 + (av - bv) ** 2)
        diam = la * lb * lab / (2.0 * tri) if tri > 0.0 else np.inf
        if diam > reach:
            reach = diam
    if boundary:
        reach = np.inf
    return area, boundary, reach


@njit(cache=True)
def _star_is_certain(u: np.ndarray, v: np.ndarray, m: int, reach: float) -> bool:
    """Whether the star's reach lies well inside the patch: the farthest of the
    ``m`` neighbours bounds the region the patch covers (3-D distance >= in-plane
    distance, so this is conservative)."""
    far = 0.0
    for j in range(1, m):
        r = np.sqrt(u[j] ** 2 + v[j] ** 2)
        if r > far:
            far = r
    return reach < 0.95 * far


@njit(cache=True, parallel=True)
def star_areas(
    points: np.ndarray,
    centers: np.ndarray,
    neighbors: np.ndarray,
    valid: np.ndarray,
    e1: np.ndarray,
    e2: np.ndarray,
    normals: np.ndarray,
    lift: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-point star area in the local Delaunay of its projected neighbours.

    The connectivity comes from the projection onto the tangent plane, the
    triangle areas from the 3-D points on the rows of ``lift`` (see
    :func:`star_area_2d`).

    Parameters
    ----------
    points : ndarray of shape (n_all, 3)
    centers : ndarray of shape (n,)
        Index of the centre point of each row.
    neighbors : ndarray of shape (n, k)
        Indices of each centre's neighbours, the centre itself excluded.
    valid : ndarray of shape (n, k) of bool
        Which neighbours take part (those on the centre's own sheet).
    e1, e2, normals : ndarray of shape (n, 3)
        Orthonormal frame at each centre.
    lift : ndarray of shape (n,) of bool
        Rows whose triangles are measured in 3-D (walls and creases); the
        others keep the planar area.

    Returns
    -------
    areas : ndarray of shape (n,)
        One third of the star's area (the vertex's share of it).
    boundary : ndarray of shape (n,) of bool
    certain : ndarray of shape (n,) of bool
        The star's circumcircles stay inside the patch, so no point outside the
        k neighbours could change it.
    """
    n, k = neighbors.shape
    areas = np.empty(n)
    boundary = np.zeros(n, dtype=np.bool_)
    certain = np.zeros(n, dtype=np.bool_)
    for i in prange(n):
        u = np.empty(k + 1)
        v = np.empty(k + 1)
        w = np.empty(k + 1)
        u[0] = 0.0
        v[0] = 0.0
        w[0] = 0.0
        p = centers[i]
        m = 1
        for j in range(k):
            if not valid[i, j]:
                continue
            q = neighbors[i, j]
            d0 = points[q, 0] - points[p, 0]
            d1 = points[q, 1] - points[p, 1]
            d2 = points[q, 2] - points[p, 2]
            u[m] = d0 * e1[i, 0] + d1 * e1[i, 1] + d2 * e1[i, 2]
            v[m] = d0 * e2[i, 0] + d1 * e2[i, 1] + d2 * e2[i, 2]
            w[m] = d0 * normals[i, 0] + d1 * normals[i, 1] + d2 * normals[i, 2]
            m += 1
        work = np.empty((m + 1, 3))
        a, b, reach = star_area_2d(u[:m], v[:m], w[:m], 0, work, lift[i])
        areas[i] = a / 3.0
        boundary[i] = b
        certain[i] = _star_is_certain(u, v, m, reach)
    return areas, boundary, certain


@njit(cache=True, parallel=True)
def patch_areas(
    points: np.ndarray, indptr: np.ndarray, indices: np.ndarray, e1: np.ndarray, e2: np.ndarray
) -> np.ndarray:
    """Areas A_q of every neighbour q *in p's own local triangulation* (the PCL).

    For row p of a CSR pattern (neighbours of p, p excluded), project the patch
    {p} ∪ N(p) onto p's tangent plane, and for each q in N(p) compute one third
    of q's star area in the Delaunay of that projection.

    Returns
    -------
    data : ndarray of shape (nnz,)
        Aligned with ``indices``.
    """
    n = indptr.shape[0] - 1
    out = np.empty(indices.shape[0])
    for i in prange(n):
        start = indptr[i]
        stop = indptr[i + 1]
        m = stop - start
        u = np.empty(m + 1)
        v = np.empty(m + 1)
        u[0] = 0.0
        v[0] = 0.0
        for j in range(m):
            q = indices[start + j]
            d0 = points[q, 0] - points[i, 0]
            d1 = points[q, 1] - points[i, 1]
            d2 = points[q, 2] - points[i, 2]
            u[j + 1] = d0 * e1[i, 0] + d1 * e1[i, 1] + d2 * e1[i, 2]
            v[j + 1] = d0 * e2[i, 0] + d1 * e2[i, 1] + d2 * e2[i, 2]
        work = np.empty((m + 2, 3))
        flat = np.zeros(m + 1)
        for j in range(m):
            a, _, _ = star_area_2d(u, v, flat, j + 1, work, False)
            out[start + j] = a / 3.0
    return out


@njit(cache=True, parallel=True)
def unfolded_star_areas(
    points: np.ndarray,
    centers: np.ndarray,
    neighbors: np.ndarray,
    valid: np.ndarray,
    e1: np.ndarray,
    e2: np.ndarray,
    normals: np.ndarray,
    point_normals: np.ndarray,
    point_planarity: np.ndarray,
    flat_planarity: float,
    crease_cos: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`star_areas` with the neighbours on another face unfolded into the centre's plane.

    Near a crease (:mod:`hks.creases`) the other face is the plane of the
    neighbour, among those with a clear plane of their own (planarity below
    ``flat_planarity``), whose normal ``n_o`` turns most from the centre's,
    by theta (more than ``arccos(crease_cos)``, else nothing is unfolded).  A
    neighbour q that lies h = |(q - p).n_p| off the centre's plane is b = h /
    sin(theta) from the edge, and its projection falls b (1 - cos(theta))
    short of where the surface, developed flat across the edge, puts it: it
    is moved out by that much along the in-plane part of ``n_o`` (away from
    the centre).  Then the planar Delaunay and its areas are those of the
    developed surface: intrinsic, and with no 3-D triangle to measure the
    noise.  The turn is taken from the clear face, not from q's own normal:
    right at the edge q has no plane and its normal leans half way.  Where
    both the centre and q have a clear plane and they turn by less than a
    crease, q is on the centre's own (perhaps curved) face and is not moved.  On a
    point right on the edge (normal half way between the faces) both faces
    are unfolded alike.  Same returns as :func:`star_areas`.
    """
    n, k = neighbors.shape
    areas = np.empty(n)
    boundary = np.zeros(n, dtype=np.bool_)
    certain = np.zeros(n, dtype=np.bool_)
    for i in prange(n):
        p = centers[i]
        # the other face: the clear-plane neighbour whose normal turns most
        best = crease_cos
        ou = 0.0
        ov = 0.0
        for j in range(k):
            q = neighbors[i, j]
            if not valid[i, j] or not point_planarity[q] < flat_planarity:
                continue
            c = abs(
                point_normals[q, 0] * normals[i, 0]
                + point_normals[q, 1] * normals[i, 1]
                + point_normals[q, 2] * normals[i, 2]
            )
            if c < best:
                best = c
                ou = point_normals[q, 0] * e1[i, 0] + point_normals[q, 1] * e1[i, 1]
                ou += point_normals[q, 2] * e1[i, 2]
                ov = point_normals[q, 0] * e2[i, 0] + point_normals[q, 1] * e2[i, 1]
                ov += point_normals[q, 2] * e2[i, 2]
        sin2 = ou * ou + ov * ov
        # b (1 - cos) per unit of h, along (ou, ov) whose norm is sin
        per_h = (
            (1.0 - np.sqrt(max(0.0, 1.0 - sin2))) / sin2 / np.sqrt(sin2) if sin2 > 1e-12 else 0.0
        )
        u = np.empty(k + 1)
        v = np.empty(k + 1)
        w = np.zeros(k + 1)
        u[0] = 0.0
        v[0] = 0.0
        m = 1
        for j in range(k):
            if not valid[i, j]:
                continue
            q = neighbors[i, j]
            d0 = points[q, 0] - points[p, 0]
            d1 = points[q, 1] - points[p, 1]
            d2 = points[q, 2] - points[p, 2]
            uu = d0 * e1[i, 0] + d1 * e1[i, 1] + d2 * e1[i, 2]
            vv = d0 * e2[i, 0] + d1 * e2[i, 1] + d2 * e2[i, 2]
            h = abs(d0 * normals[i, 0] + d1 * normals[i, 1] + d2 * normals[i, 2])
            s = per_h * h if ou * uu + ov * vv >= 0.0 else -per_h * h
            if point_planarity[p] < flat_planarity and point_planarity[q] < flat_planarity:
                # a neighbour whose clear plane turns from the centre's clear
                # one by less than a crease is on the centre's own face and
                # stays: on a curved face (a hole's wall, a fillet) it lies
                # s^2 / 2R off the plane and was moved as if across the edge
                # (abc4.stl, crease rows 2-3 spacings from an edge on curved
                # faces: 1.046 of their true area, the part 1.014)
                cp = abs(
                    point_normals[q, 0] * normals[i, 0]
                    + point_normals[q, 1] * normals[i, 1]
                    + point_normals[q, 2] * normals[i, 2]
                )
                if cp > crease_cos:
                    s = 0.0
            u[m] = uu + s * ou
            v[m] = vv + s * ov
            m += 1
        work = np.empty((m + 1, 3))
        a, b, reach = star_area_2d(u[:m], v[:m], w[:m], 0, work, False)
        areas[i] = a / 3.0
        boundary[i] = b
        certain[i] = _star_is_certain(u, v, m, reach)
    return areas, boundary, certain
