"""The Laplacian of a triangle mesh: intrinsic Delaunay cotan, lumped mass, any mesh.

The cotan Laplacian of a CAD triangulation is poor as it stands: long thin
triangles have obtuse angles whose negative cotangents give negative weights
(the operator is then no longer a graph Laplacian, its eigenvectors oscillate),
and edges shared by three or more faces or by one have no two-sided stencil.
Following Sharp & Crane ("A Laplacian for Nonmanifold Triangle Meshes", SGP
2020, the method of robust-laplacian's ``mesh_laplacian``), we

1. *mollify*: add one small length delta to every edge, the least that makes
   every triangle satisfy the triangle inequality by ``mollify_factor`` times the
   mean edge length (degenerate triangles get a tiny, finite area);
2. build the *tufted cover*: every face twice (front and back), glued around
   each edge front-to-back in the angular order of the faces about the edge, so
   that every edge has exactly two sides (a boundary edge glues a face's front to
   its own back, a non-manifold edge's faces pair up in turn);
3. *flip to intrinsic Delaunay*: an edge whose opposite angles sum to more than
   pi is replaced by the other diagonal of its two triangles, with the new length
   computed from the triangles laid out in the plane (the surface does not change,
   only how it is cut into triangles), until no edge needs a flip;
4. assemble the cotan weights and the barycentric lumped mass (a third of each
   triangle's area to each corner) of the cover, and halve both (the cover is
   two sheets).

The result is symmetric, has non-negative edge weights (Delaunay), zero row
sums, and a positive mass on every vertex a face uses.  The flips are a compiled
(numba) edge queue over flat arrays: face corners, edge lengths and, for every
face side, the side glued to it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy import sparse

from .errors import DegenerateGeometryError
from .laplacian import DEFAULT_T_FACTOR, LaplacianOperator
from .mesh import TriangleMesh

DEFAULT_MOLLIFY_FACTOR = 1e-5
# an edge is flipped when its cotan weight is below -DELAUNAY_EPS (geometry-central's rule)
DELAUNAY_EPS = 1e-6


def mesh_laplacian(
    vertices: np.ndarray, faces: np.ndarray, *, mollify_factor: float = DEFAULT_MOLLIFY_FACTOR
) -> tuple[sparse.csr_matrix, sparse.dia_matrix]:
    """``(L, M)`` of a triangle mesh: intrinsic Delaunay cotan Laplacian, lumped mass.

    Parameters
    ----------
    vertices : ndarray of shape (n, 3)
    faces : ndarray of shape (m, 3)
        Any triangles: slivers, degenerate and non-manifold edges are fine.
    mollify_factor : float
        Triangle-inequality margin, relative to the mean edge length.

    Returns
    -------
    L : csr_matrix of shape (n, n)
        Positive semi-definite (``L = -Delta``): off-diagonals <= 0, rows sum to 0.
    M : dia_matrix of shape (n, n)
        Lumped mass (zero on a vertex no face uses).
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    n, m = v.shape[0], f.shape[0]
    if m == 0:
        raise DegenerateGeometryError("the mesh has no faces")
    lengths = np.stack(
        [np.linalg.norm(v[f[:, (i + 1) % 3]] - v[f[:, (i + 2) % 3]], axis=1) for i in range(3)],
        axis=1,
    )
    lengths = _mollify(f, lengths, mollify_factor)
    fv, fl, glue = _tufted_cover(v, f, lengths)
    _flip_to_delaunay(fv, fl, glue, DELAUNAY_EPS)
    rows, cols, w, mass = _cotan_assembly(fv, fl, n)
    W = sparse.csr_matrix((w, (rows, cols)), shape=(n, n))
    # each side of an edge was stored once, in its own direction: W + W^T holds the
    # whole weight of every edge in both entries, exactly symmetric
    W = W + W.T
    deg = np.asarray(W.sum(axis=1)).ravel()
    L = (sparse.diags(deg) - W).tocsr()
    L.sort_indices()
    return L, sparse.diags(mass).todia()


def mesh_operator(
    mesh: TriangleMesh, *, mollify_factor: float = DEFAULT_MOLLIFY_FACTOR
) -> LaplacianOperator:
    """:func:`mesh_laplacian` as a :class:`~hks.laplacian.LaplacianOperator` (method "mesh").

    ``spacing`` is sqrt(mean vertex area) as for points; ``t`` (which no mesh
    kernel has) is what a cloud of that spacing would get, ``2 spacing^2``, so
    that the small-time scales of a mesh and of a scan of the part line up.
    """
    L, M = mesh_laplacian(mesh.vertices, mesh.faces, mollify_factor=mollify_factor)
    areas = np.asarray(M.diagonal(), dtype=np.float64)
    if not np.all(areas > 0):
        raise DegenerateGeometryError(
            f"{int((areas <= 0).sum())} mesh vertices have no area (no face uses them)"
        )
    spacing = float(math.sqrt(areas.mean()))
    n_boundary = int(mesh.stats.get("n_boundary_edges", 0))
    warnings = []
    if n_boundary:
        warnings.append(f"the mesh has {n_boundary} boundary edges (it is not closed)")
    n_nm = int(mesh.stats.get("n_nonmanifold_edges", 0))
    if n_nm:
        warnings.append(f"the mesh has {n_nm} non-manifold edges (shared by 3 or more faces)")
    return LaplacianOperator(
        L=L,
        M=M,
        areas=areas,
        spacing=spacing,
        t=DEFAULT_T_FACTOR * spacing**2,
        method="mesh",
        n_boundary=n_boundary,
        mean_degree=float(L.nnz / L.shape[0] - 1),
        warnings=warnings,
        points=np.ascontiguousarray(mesh.vertices, dtype=np.float64),
    )


def _mollify(f: np.ndarray, lengths: np.ndarray, factor: float) -> np.ndarray:
    """Add the least delta that gives every triangle a margin of ``factor * mean edge``."""
    if not factor > 0:
        return lengths
    e = np.sort(np.concatenate([f[:, [1, 2]], f[:, [2, 0]], f[:, [0, 1]]]), axis=1)
    _, first = np.unique(e, axis=0, return_index=True)
    mean_edge = float(lengths.T.ravel()[first].mean())
    margin = factor * mean_edge
    # for every corner: l_i - l_j - l_k + margin must be <= 0
    total = lengths.sum(axis=1, keepdims=True)
    eps = float(max(0.0, np.max(2.0 * lengths - total + margin)))
    return lengths + eps


def _tufted_cover(
    v: np.ndarray, f: np.ndarray, lengths: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corners, lengths and gluing of the tufted cover (faces m..2m-1 are the backs).

    Side ``3 F + i`` is the edge of face F opposite its corner i, running from
    corner i+1 to corner i+2.  The back of face f lists its corners as (0, 2, 1),
    so front side i is back side ``_BACK[i]``.
    """
    m = f.shape[0]
    back = f[:, [0, 2, 1]]
    fv = np.concatenate([f, back]).astype(np.int64)
    fl = np.concatenate([lengths, lengths[:, [0, 2, 1]]])
    glue = np.full((2 * m, 3), -1, dtype=np.int64)
    side_i = np.tile(np.arange(3), m)
    face = np.repeat(np.arange(m), 3)
    tail = f[face, (side_i + 1) % 3]
    tip = f[face, (side_i + 2) % 3]
    key = np.stack([np.minimum(tail, tip), np.maximum(tail, tip)], axis=1)
    plus = tail < tip  # the front runs along the edge's canonical direction (low -> high)
    front_side = 3 * face + side_i
    back_side = 3 * (m + face) + np.array([0, 2, 1])[side_i]
    # the copy of each face whose side runs low -> high (P) and the other (N)
    p_side = np.where(plus, front_side, back_side)
    n_side = np.where(plus, back_side, front_side)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    flat = glue.reshape(-1)
    for d in np.unique(counts):
        groups = np.flatnonzero(counts == d)
        members = order[starts[groups][:, None] + np.arange(d)[None, :]]  # (g, d)
        if d >= 3:
            members = np.array([_angular_order(v, key[g[0]], f[face[g]], g) for g in members])
        # glue N_k to P_{k+1} around the edge (d = 1: a face's front to its back)
        nxt = np.roll(members, -1, axis=1)
        a, b = n_side[members].ravel(), p_side[nxt].ravel()
        flat[a] = b
        flat[b] = a
    return fv, fl, glue


def _angular_order(v: np.ndarray, edge: np.ndarray, tris: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Members ``g`` sorted by decreasing angle of their third vertex about the edge."""
    p0, p1 = v[edge[0]], v[edge[1]]
    axis = p1 - p0
    axis = axis / max(np.linalg.norm(axis), 1e-300)
    # any unit vector perpendicular to the axis, then its right-handed partner
    ref = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - axis * (ref @ axis)
    x /= np.linalg.norm(x)
    y = np.cross(axis, x)
    third = np.array([next(c for c in t if c != edge[0] and c != edge[1]) for t in tris])
    out = v[third] - p0
    ang = np.arctan2(out @ y, out @ x)
    return g[np.argsort(-ang, kind="stable")]


@njit(cache=True)
def _area(a: float, b: float, c: float) -> float:
    # Heron's formula in its stable form (Kahan): sort a >= b >= c
    if a < b:
        a, b = b, a
    if b < c:
        b, c = c, b
    if a < b:
        a, b = b, a
    s = (a + (b + c)) * (c - (a - b)) * (c + (a - b)) * (a + (b - c))
    return 0.25 * math.sqrt(s) if s > 0 else 0.0


@njit(cache=True)
def _half_cot(li: float, lj: float, lk: float, area: float) -> float:
    """Half the cotangent of the angle opposite the side of length li."""
    if area <= 0:
        return 0.0
    return (lj * lj + lk * lk - li * li) / (8.0 * area)


@njit(cache=True)
def _edge_weight(fv: np.ndarray, fl: np.ndarray, glue: np.ndarray, s: int) -> float:
    f, i = s // 3, s % 3
    t = glue[f, i]
    g, j = t // 3, t % 3
    wf = _half_cot(
        fl[f, i], fl[f, (i + 1) % 3], fl[f, (i + 2) % 3], _area(fl[f, 0], fl[f, 1], fl[f, 2])
    )
    wg = _half_cot(
        fl[g, j], fl[g, (j + 1) % 3], fl[g, (j + 2) % 3], _area(fl[g, 0], fl[g, 1], fl[g, 2])
    )
    return wf + wg


@njit(cache=True)
def _flip_to_delaunay(fv: np.ndarray, fl: np.ndarray, glue: np.ndarray, eps: float) -> int:
    """Flip non-Delaunay edges until none is left; returns the number of flips.

    Sweeps over every side until a sweep flips nothing (a flip renumbers the
    sides of its two faces, so a queue of side ids would go stale).
    """
    n_sides = fv.shape[0] * 3
    flips = 0
    max_sweeps = 10000
    new_side = np.empty(4, dtype=np.int64)
    old_side = np.empty(4, dtype=np.int64)
    partner = np.empty(4, dtype=np.int64)
    for _ in range(max_sweeps):
        flipped = 0
        for s in range(n_sides):
            f, i = s // 3, s % 3
            t = glue[f, i]
            if t < s:
                continue  # each edge once a sweep, from its lower side
            g, j = t // 3, t % 3
            if f == g:
                continue  # an edge with the same face on both sides cannot be flipped
            if _edge_weight(fv, fl, glue, s) >= -eps:
                continue
            i1, i2 = (i + 1) % 3, (i + 2) % 3
            j1, j2 = (j + 1) % 3, (j + 2) % 3
            c, a = fv[f, i], fv[f, i1]
            b, d = fv[f, i2], fv[g, j]
            l_ab, l_bc, l_ca = fl[f, i], fl[f, i1], fl[f, i2]
            l_ad, l_db = fl[g, j1], fl[g, j2]
            # lay out the two triangles in the plane: a at 0, b on the x axis
            cx = (l_ab * l_ab + l_ca * l_ca - l_bc * l_bc) / (2.0 * l_ab)
            cy = math.sqrt(max(l_ca * l_ca - cx * cx, 0.0))
            dx = (l_ab * l_ab + l_ad * l_ad - l_db * l_db) / (2.0 * l_ab)
            dy = -math.sqrt(max(l_ad * l_ad - dx * dx, 0.0))
            l_cd = math.hypot(cx - dx, cy - dy)
            if not (l_cd > 0) or not math.isfinite(l_cd):
                continue
            # new faces: f = (c, a, d), g = (d, b, c); the diagonal is side 1 of both
            old_side[0] = 3 * g + j1  # a-d -> f side 0
            old_side[1] = 3 * f + i2  # c-a -> f side 2
            old_side[2] = 3 * f + i1  # b-c -> g side 0
            old_side[3] = 3 * g + j2  # d-b -> g side 2
            new_side[0] = 3 * f + 0
            new_side[1] = 3 * f + 2
            new_side[2] = 3 * g + 0
            new_side[3] = 3 * g + 2
            for k in range(4):
                partner[k] = glue[old_side[k] // 3, old_side[k] % 3]
            for k in range(4):  # a partner among the four old sides moves with them
                for q in range(4):
                    if partner[k] == old_side[q]:
                        partner[k] = new_side[q]
                        break
            fv[f, 0], fv[f, 1], fv[f, 2] = c, a, d
            fv[g, 0], fv[g, 1], fv[g, 2] = d, b, c
            fl[f, 0], fl[f, 1], fl[f, 2] = l_ad, l_cd, l_ca
            fl[g, 0], fl[g, 1], fl[g, 2] = l_bc, l_cd, l_db
            glue[f, 1] = 3 * g + 1
            glue[g, 1] = 3 * f + 1
            for k in range(4):
                ns, p = new_side[k], partner[k]
                glue[ns // 3, ns % 3] = p
                glue[p // 3, p % 3] = ns
            flipped += 1
        flips += flipped
        if flipped == 0:
            break
    return flips


@njit(cache=True)
def _cotan_assembly(
    fv: np.ndarray, fl: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Off-diagonal weights (half cotans, halved for the two sheets) and lumped mass."""
    m2 = fv.shape[0]
    rows = np.empty(3 * m2, dtype=np.int64)
    cols = np.empty(3 * m2, dtype=np.int64)
    w = np.zeros(3 * m2)
    mass = np.zeros(n)
    k = 0
    for f in range(m2):
        area = _area(fl[f, 0], fl[f, 1], fl[f, 2])
        for i in range(3):
            u, v = fv[f, (i + 1) % 3], fv[f, (i + 2) % 3]
            rows[k] = u
            cols[k] = v
            if u != v:  # a loop edge couples a vertex to itself: no weight
                w[k] = 0.5 * _half_cot(fl[f, i], fl[f, (i + 1) % 3], fl[f, (i + 2) % 3], area)
            k += 1
            mass[fv[f, i]] += 0.5 * area / 3.0
    return rows, cols, w, mass
