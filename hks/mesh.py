"""Triangle meshes: the data type, cleaning (welding, degenerate faces) and refinement.

A CAD model is how a factory describes the good part; its triangles are exact,
but CAD triangulations are made for display: long thin triangles, vertices only
where the surface curves.  The analysis therefore

* welds vertices that coincide (STL stores every triangle's corners separately),
  drops faces that are degenerate (two equal corners) or repeated, and drops
  vertices no face uses (:func:`clean_mesh`);
* splits every edge longer than a target length at its midpoint, repeatedly,
  until none is (:func:`refine_mesh`): the vertices, which carry the signature,
  then sample the whole surface about as densely as a scan would, and the
  linear finite elements resolve the eigenfunctions.  Splitting keeps the
  surface exactly (midpoints of flat triangles lie on them) and keeps every
  original vertex, so sharp edges and corners stay where they are.

The Laplacian of a mesh is :mod:`hks.mesh_laplacian`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import DegenerateGeometryError, InvalidCloudError, TooFewPointsError

# vertices closer than this fraction of the bounding-box diagonal are welded
DEFAULT_WELD_TOLERANCE = 1e-9
# refinement targets this many vertices by default (about what a scan of the
# part gives); the longest-edge rule below turns it into an edge length
DEFAULT_MESH_VERTICES = 20000
# longest-edge bisection down to a longest edge h leaves edges between h/2 and h
# and about area / (0.4 h^2) vertices (measured on boxes and cylinders):
# h = EDGE_PER_SPACING * sqrt(area / n_vertices)
EDGE_PER_SPACING = 1.9
# refinement stops here whatever the target (a safety net against tiny targets)
MAX_REFINE_ROUNDS = 40


@dataclass(frozen=True)
class TriangleMesh:
    """A triangle mesh.

    Attributes
    ----------
    vertices : ndarray of shape (n, 3), float64
    faces : ndarray of shape (m, 3), int64
        Vertex indices of each triangle.
    input_index : ndarray of shape (n,), int64
        For each vertex, the row of the file it comes from (for STL, the
        first corner it was welded from: facet * 3 + corner), or -1 for a
        vertex that refinement added.
    n_input : int
        Vertex rows in the file (for STL, 3 per facet).
    offset : ndarray of shape (3,)
        Subtracted centre (``vertices + offset`` are the file's coordinates);
        zero until :func:`clean_mesh` centres the mesh.
    format : str or None
    warnings : tuple of str
    stats : dict
        What cleaning and refinement did (welded, degenerate faces, components...).
    """

    vertices: np.ndarray
    faces: np.ndarray
    input_index: np.ndarray | None = None
    n_input: int = -1
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    format: str | None = None
    warnings: tuple[str, ...] = ()
    stats: dict[str, int | float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.input_index is None:
            object.__setattr__(self, "input_index", np.arange(self.vertices.shape[0]))
        if self.n_input < 0:
            object.__setattr__(self, "n_input", int(self.vertices.shape[0]))

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def area(self) -> float:
        return float(face_areas(self.vertices, self.faces).sum())


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def weld(vertices: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than ``tolerance`` (absolute); first occurrence kept.

    Returns ``(keep, inverse)``: the kept rows in file order, and for every row
    the index of its kept representative among them.  Coordinates are snapped
    to a grid of ``tolerance`` for the grouping, so two vertices within
    ``tolerance`` of each other but on both sides of a grid line stay apart; the
    exact duplicates STL writes (bit-identical floats) always merge.
    """
    n = vertices.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    key = np.round(vertices / tolerance) if tolerance > 0 else vertices.copy()
    key = np.ascontiguousarray(key, dtype=np.float64)
    _, first, inverse = np.unique(
        key.view(np.dtype((np.void, 24))).ravel(), return_index=True, return_inverse=True
    )
    order = np.argsort(first, kind="stable")  # unique groups in file order
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return first[order].astype(np.int64), rank[inverse.ravel()].astype(np.int64)


def clean_mesh(
    mesh: TriangleMesh,
    *,
    weld_tolerance: float = DEFAULT_WELD_TOLERANCE,
    max_points: int | None = None,
    min_vertices: int = 30,
) -> TriangleMesh:
    """Weld, drop degenerate/repeated faces and unused vertices, centre.

    ``weld_tolerance`` is relative to the bounding-box diagonal.  Raises
    :class:`InvalidCloudError` for NaN coordinates or out-of-range indices,
    :class:`DegenerateGeometryError` when no face has area.
    """
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise InvalidCloudError(f"faces must have shape (m, 3), got {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
        raise InvalidCloudError(
            f"a face refers to vertex {int(f.max()) if f.max() >= v.shape[0] else int(f.min())}; "
            f"the mesh has {v.shape[0]} vertices (0 to {v.shape[0] - 1})"
        )
    if f.shape[0] == 0:
        raise DegenerateGeometryError("the mesh has no faces")
    used = np.unique(f)
    if not np.all(np.isfinite(v[used])):
        raise InvalidCloudError("the mesh has NaN or infinite vertex coordinates")
    warnings = list(mesh.warnings)
    lo, hi = v[used].min(axis=0), v[used].max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    if not diag > 0:
        raise DegenerateGeometryError("all vertices of the mesh are at one point")
    keep, inverse = weld(v, weld_tolerance * diag)
    f2 = inverse[f]
    n_welded = v.shape[0] - keep.size
    # degenerate: two equal corners (after welding) or no area
    distinct = (f2[:, 0] != f2[:, 1]) & (f2[:, 1] != f2[:, 2]) & (f2[:, 0] != f2[:, 2])
    vk = v[keep]
    area = face_areas(vk, f2)
    good = distinct & (area > (1e-14 * diag) ** 2)
    n_degenerate = int((~good).sum())
    f2 = f2[good]
    # repeated faces (the same three vertices, either orientation)
    _, uniq = np.unique(np.sort(f2, axis=1), axis=0, return_index=True)
    n_repeated = f2.shape[0] - uniq.size
    f2 = f2[np.sort(uniq)]
    if f2.shape[0] == 0:
        raise DegenerateGeometryError("every face of the mesh is degenerate (no area)")
    used2 = np.unique(f2)
    remap = np.full(keep.size, -1, dtype=np.int64)
    remap[used2] = np.arange(used2.size)
    f3 = remap[f2]
    v3 = vk[used2]
    idx = np.asarray(mesh.input_index)[keep][used2]
    if v3.shape[0] < min_vertices:
        raise TooFewPointsError(
            f"the mesh has {v3.shape[0]} vertices after welding; at least {min_vertices} "
            "are needed (it is refined before the analysis, but needs some to start)",
            n_points=int(v3.shape[0]),
            required=min_vertices,
        )
    if max_points is not None and v3.shape[0] > max_points:
        raise InvalidCloudError(
            f"the mesh has {v3.shape[0]} vertices; the limit is {max_points}",
            n_points=int(v3.shape[0]),
            max_points=max_points,
        )
    if n_welded:
        warnings.append(f"{n_welded} duplicate vertices welded")
    if n_degenerate:
        warnings.append(f"{n_degenerate} degenerate faces (no area) dropped")
    if n_repeated:
        warnings.append(f"{n_repeated} repeated faces dropped")
    offset = 0.5 * (v3.min(axis=0) + v3.max(axis=0))
    stats: dict[str, int | float] = {
        **mesh.stats,
        "n_faces_input": int(f.shape[0]),
        "n_vertices_welded": int(n_welded),
        "n_degenerate_faces": n_degenerate,
        "n_repeated_faces": int(n_repeated),
        "n_nonmanifold_edges": nonmanifold_edges(f3),
        "n_boundary_edges": boundary_edges(f3),
    }
    return TriangleMesh(
        vertices=v3 - offset,
        faces=f3,
        input_index=idx,
        n_input=mesh.n_input,
        offset=np.asarray(mesh.offset, dtype=np.float64) + offset,
        format=mesh.format,
        warnings=tuple(warnings),
        stats=stats,
    )


def _edge_counts(faces: np.ndarray) -> np.ndarray:
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return counts


def nonmanifold_edges(faces: np.ndarray) -> int:
    """Edges shared by more than two faces."""
    return int((_edge_counts(faces) > 2).sum())


def boundary_edges(faces: np.ndarray) -> int:
    """Edges of a single face."""
    return int((_edge_counts(faces) == 1).sum())


def target_edge_length(area: float, n_vertices: int) -> float:
    """Longest edge that leaves about ``n_vertices`` vertices on ``area``."""
    return EDGE_PER_SPACING * math.sqrt(area / max(n_vertices, 1))


def refine_mesh(
    mesh: TriangleMesh, max_edge: float, *, max_vertices: int | None = None
) -> TriangleMesh:
    """Split every edge longer than ``max_edge`` at its midpoint until none is.

    With ``max_vertices``, refinement stops before a round that would exceed it
    (some edges then stay longer than ``max_edge``; ``stats["refinement_capped"]``).

    Each round splits all long edges at once; a face with one, two or three
    split edges becomes two, three or four triangles (with two, the quad is cut
    along its shorter diagonal).  An edge shared by several faces (non-manifold)
    gets one midpoint for all of them, so the mesh stays connected as it was.
    Added vertices have ``input_index`` -1.
    """
    if not max_edge > 0:
        raise InvalidCloudError("the refinement edge length must be positive")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    n0 = v.shape[0]
    capped = False
    for _ in range(MAX_REFINE_ROUNDS):
        edges = np.sort(np.stack([f[:, [1, 2]], f[:, [2, 0]], f[:, [0, 1]]], axis=1), axis=2)
        flat = edges.reshape(-1, 2)
        uniq, inv = np.unique(flat, axis=0, return_inverse=True)
        inv = inv.ravel().reshape(-1, 3)  # edge i of a face is opposite its corner i
        length = np.linalg.norm(v[uniq[:, 0]] - v[uniq[:, 1]], axis=1)
        long = length > max_edge
        if not long.any():
            break
        if max_vertices is not None and v.shape[0] + int(long.sum()) > max_vertices:
            capped = True
            break
        mid_id = np.full(uniq.shape[0], -1, dtype=np.int64)
        mid_id[long] = v.shape[0] + np.arange(int(long.sum()))
        v = np.vstack([v, 0.5 * (v[uniq[long, 0]] + v[uniq[long, 1]])])
        m = mid_id[inv]  # (faces, 3): midpoint of the edge opposite each corner, or -1
        f = _split_faces(f, m, v)
    stats = {
        **mesh.stats,
        "n_vertices_added": int(v.shape[0] - n0),
        "refinement_capped": int(capped),
    }
    idx = np.concatenate([np.asarray(mesh.input_index), np.full(v.shape[0] - n0, -1)])
    return TriangleMesh(
        vertices=v,
        faces=f,
        input_index=idx.astype(np.int64),
        n_input=mesh.n_input,
        offset=mesh.offset,
        format=mesh.format,
        warnings=mesh.warnings,
        stats=stats,
    )


def _split_faces(f: np.ndarray, m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Sub-triangles of each face given the midpoints of its split edges (-1: not split).

    Orientation is kept: corners (a, b, c) in order, m[i] on the edge opposite i.
    """
    n_split = (m >= 0).sum(axis=1)
    out = [f[n_split == 0]]
    # rotate every face so that its split edges come first in a fixed pattern
    for k in (1, 2, 3):
        sel = np.flatnonzero(n_split == k)
        if sel.size == 0:
            continue
        ff, mm = f[sel], m[sel]
        if k == 1:
            r = np.argmax(mm >= 0, axis=1)  # the corner opposite the split edge
        elif k == 2:
            r = np.argmax(mm < 0, axis=1)  # the corner opposite the unsplit edge
        else:
            r = np.zeros(sel.size, dtype=np.int64)
        rows = np.arange(sel.size)[:, None]
        rot = (r[:, None] + np.arange(3)[None, :]) % 3
        a, b, c = (ff[rows, rot][:, i] for i in range(3))
        ma, mb, mc = (mm[rows, rot][:, i] for i in range(3))
        if k == 1:  # edge bc split at ma
            out += [np.stack([a, b, ma], 1), np.stack([a, ma, c], 1)]
        elif k == 2:  # edges ca (mb) and ab (mc) split, bc kept
            out.append(np.stack([a, mc, mb], 1))
            # quad mc, b, c, mb: cut along the shorter diagonal
            d1 = np.linalg.norm(v[mc] - v[c], axis=1)
            d2 = np.linalg.norm(v[b] - v[mb], axis=1)
            s = d1 <= d2
            out += [
                np.stack([mc[s], b[s], c[s]], 1),
                np.stack([mc[s], c[s], mb[s]], 1),
                np.stack([mc[~s], b[~s], mb[~s]], 1),
                np.stack([b[~s], c[~s], mb[~s]], 1),
            ]
        else:
            out += [
                np.stack([a, mc, mb], 1),
                np.stack([mc, b, ma], 1),
                np.stack([mb, ma, c], 1),
                np.stack([ma, mb, mc], 1),
            ]
    return np.concatenate(out).astype(np.int64)
