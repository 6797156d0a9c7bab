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
    """Split edges longer than ``max_edge`` at their midpoints until none is.

    Longest-edge bisection (Rivara): each round marks the longest edge of every
    face whose longest edge exceeds ``max_edge``, then, until nothing changes,
    the longest edge of every face that has a marked edge; a face is cut from
    its longest edge's midpoint to its opposite corner and to the midpoints of
    its other marked edges (2, 3 or 4 triangles), so angles stay bounded below
    by half the mesh's smallest.  The mesh stays conforming (an edge, manifold
    or not, gets one midpoint for all its faces) and every original vertex stays.
    Measured (``bench/mesh.py``): a 12-triangle box asked for 20k vertices gets
    16k; a 64-sided cylinder (cap fans, long side strips) gets 53k, because
    conformity keeps splitting the rim edges where strips and fans meet (it got
    69k when every edge above ``max_edge`` was split in each round).

    With ``max_vertices``, refinement stops before a round that would exceed it
    (some edges then stay longer than ``max_edge``; ``stats["refinement_capped"]``).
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
        uniq, inv = np.unique(edges.reshape(-1, 2), axis=0, return_inverse=True)
        inv = inv.ravel().reshape(-1, 3)  # edge i of a face is opposite its corner i
        length = np.linalg.norm(v[uniq[:, 0]] - v[uniq[:, 1]], axis=1)
        # ties between equal lengths go to the lower edge id, the same in every face
        key = length[inv] - 1e-12 * max_edge * (inv / max(uniq.shape[0], 1))
        longest = inv[np.arange(f.shape[0]), np.argmax(key, axis=1)]
        marked = np.zeros(uniq.shape[0], dtype=bool)
        marked[longest[length[longest] > max_edge]] = True
        if not marked.any():
            break
        while True:
            need = longest[marked[inv].any(axis=1)]
            if marked[need].all():
                break
            marked[need] = True
        if max_vertices is not None and v.shape[0] + int(marked.sum()) > max_vertices:
            capped = True
            break
        mid_id = np.full(uniq.shape[0], -1, dtype=np.int64)
        mid_id[marked] = v.shape[0] + np.arange(int(marked.sum()))
        v = np.vstack([v, 0.5 * (v[uniq[marked, 0]] + v[uniq[marked, 1]])])
        m = mid_id[inv]  # (faces, 3): midpoint of the edge opposite each corner, or -1
        f = _bisect_faces(f, m, np.argmax(key, axis=1))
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


def _bisect_faces(f: np.ndarray, m: np.ndarray, longest: np.ndarray) -> np.ndarray:
    """Sub-triangles of each face from the midpoints of its marked edges (-1: not marked).

    ``longest[k]`` is the corner of face k opposite its longest edge, which is
    marked whenever any edge is.  Orientation is kept: corners (a, b, c) rotated
    so that a is opposite the longest edge bc (midpoint ma), mb on ca, mc on ab.
    """
    split = (m >= 0).any(axis=1)
    out = [f[~split]]
    ff, mm, r = f[split], m[split], longest[split]
    rows = np.arange(ff.shape[0])[:, None]
    rot = (r[:, None] + np.arange(3)[None, :]) % 3
    a, b, c = (ff[rows, rot][:, i] for i in range(3))
    ma, mb, mc = (mm[rows, rot][:, i] for i in range(3))
    has_b, has_c = mb >= 0, mc >= 0
    # the half on ab: (a, b, ma), cut again from ma to mc when ab is marked
    out.append(np.stack([a, b, ma], 1)[~has_c])
    out += [np.stack([a, mc, ma], 1)[has_c], np.stack([mc, b, ma], 1)[has_c]]
    # the half on ca: (a, ma, c), cut again from ma to mb when ca is marked
    out.append(np.stack([a, ma, c], 1)[~has_b])
    out += [np.stack([a, ma, mb], 1)[has_b], np.stack([mb, ma, c], 1)[has_b]]
    return np.concatenate(out).astype(np.int64)
