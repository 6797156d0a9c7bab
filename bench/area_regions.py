"""Where the point areas go wrong: our per-point areas summed over regions of the true mesh.

    python bench/area_regions.py [--parts "fillet r=0.18,sheet"] [--n 20000]

Same parts, points and pose as ``bench/accuracy.py``.  With N area-uniform
points on a unit-area mesh each point stands for 1/N of the surface, so the
true area of a region is (points sampled in it) / N and the ratio of our
areas summed over the region to that is the region's area bias (a
Voronoi-like share; its sampling noise is about 1 / sqrt(points in it)).
Regions come from the mesh the point was sampled on: the face is flat or
curved (an edge of it turns by less than ``SHARP_DEG``: fillet, bend, hole
wall), and the point's distance to the nearest sharp edge (turning by more)
or open boundary edge, in sample spacings.  The last columns split the same
points by what the operator did there (``hks.laplacian``: crease rows with
unfolded stars, wall rows with 3-D stars, plain rows).
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from bench.accuracy import SHARED_PARTS, generated_parts, shared_parts
from hks import laplacian
from synthetic import cad_meshes as cm
from synthetic.scans import random_rotation

SHARP_DEG = 30.0  # an edge turning more is a crease; less, a facet of a curved face
FLAT_DEG = 0.5  # faces joined by edges turning less than this are one plane
CURVED_PIECE = 0.01  # a coplanar piece under this share of the area is a facet of a curved face
BANDS = (0.0, 1.0, 2.0, 3.0, 5.0, math.inf)  # distance to a sharp edge, in spacings


def sampled_faces(mesh: cm.Mesh, n: int, seed: int) -> np.ndarray:
    """The face of each point of ``cm.sample_on_mesh(mesh, n, seed)`` (same draws)."""
    rng = np.random.default_rng(seed)
    a = mesh.triangle_areas
    return rng.choice(a.size, size=n, p=a / a.sum())


def edge_classes(mesh: cm.Mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per face: curved (an edge turns by FLAT_DEG..SHARP_DEG); the sharp and the open edges."""
    f = mesh.faces
    v = mesh.vertices[f]
    fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    owner = np.tile(np.arange(f.shape[0]), 3)
    e.sort(axis=1)
    uniq, inv, count = np.unique(e, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    starts = np.r_[0, np.cumsum(count)[:-1]]
    turn = np.zeros(uniq.shape[0])
    two = count == 2
    fa = owner[order[starts[two]]]
    fb = owner[order[starts[two] + 1]]
    turn[two] = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", fn[fa], fn[fb])), 0, 1)))
    turn[count != 2] = np.inf  # open or non-manifold: a boundary of the surface
    # a face is flat when it lies on a large coplanar piece (faces joined by
    # edges turning less than FLAT_DEG); a fillet, a bend or a hole's wall is
    # a strip of narrow facets, each its own small piece
    coplanar = turn <= FLAT_DEG
    e_faces = owner[order].reshape(-1)  # faces sorted by their edge
    first = np.repeat(starts, count)
    pair = np.flatnonzero(coplanar[inv[order]] & (np.arange(order.size) != first))
    g = sparse.coo_matrix(
        (np.ones(pair.size), (e_faces[pair], e_faces[first[pair]])), shape=(f.shape[0],) * 2
    )
    _, label = csgraph.connected_components(g, directed=False)
    piece = np.bincount(label, weights=mesh.triangle_areas)
    curved_face = piece[label] < CURVED_PIECE * mesh.area
    sharp = uniq[(turn > SHARP_DEG) & np.isfinite(turn)]
    open_ = uniq[~np.isfinite(turn)]
    return curved_face, sharp, open_


def distance_to_edges(points: np.ndarray, verts: np.ndarray, edges: np.ndarray, step: float):
    """Distance from each point to the nearest of ``edges`` (sampled every ``step``)."""
    if edges.shape[0] == 0:
        return np.full(points.shape[0], np.inf)
    a, b = verts[edges[:, 0]], verts[edges[:, 1]]
    length = np.linalg.norm(b - a, axis=1)
    m = np.maximum(1, np.ceil(length / step).astype(int))
    which = np.repeat(np.arange(edges.shape[0]), m + 1)
    t = np.concatenate([np.linspace(0, 1, k + 1) for k in m])
    samples = a[which] + t[:, None] * (b - a)[which]
    return cKDTree(samples).query(points, workers=-1)[0]


def operator_rows(pts: np.ndarray):
    """Areas and the rows the operator lifted / unfolded (the last _vertex_areas call)."""
    seen: dict[str, np.ndarray] = {}
    original = laplacian._vertex_areas

    def spy(p, frames, tree, sheets, lift, unfold=None):  # type: ignore[no-untyped-def]
        seen["walled"] = sheets.walled.copy()
        seen["unfold"] = unfold.copy() if unfold is not None else np.zeros(p.shape[0], dtype=bool)
        return original(p, frames, tree, sheets, lift, unfold)

    laplacian._vertex_areas = spy  # type: ignore[assignment]
    try:
        op = laplacian.estimate_operator(pts)
    finally:
        laplacian._vertex_areas = original  # type: ignore[assignment]
    return op.areas, seen["walled"], seen["unfold"]


def row(label: str, sel: np.ndarray, ratio: np.ndarray, n: int) -> str:
    k = int(sel.sum())
    if k == 0:
        return f"  {label:<28} {0:>6}"
    r = float(ratio[sel].mean())
    # contribution to the total area error, in % of the part's area
    contrib = 100.0 * (ratio[sel] - 1.0).sum() / n
    return f"  {label:<28} {k:>6} {100 * k / n:>6.1f}% {r:>7.3f} {contrib:>+7.2f}%"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", default="fillet r=0.18,sheet,plate 3,abc4")
    ap.add_argument("--n", type=int, default=20_000)
    ap.add_argument("--shared-dir", default=SHARED_PARTS)
    args = ap.parse_args()
    parts = generated_parts()
    parts.update(shared_parts(args.shared_dir))
    pre = tuple(p.strip() for p in args.parts.split(","))
    parts = {k: v for k, v in parts.items() if k.startswith(pre)}
    n = args.n
    eps = 1.0 / math.sqrt(n)
    for name, build in parts.items():
        mesh, _ = cm.scaled_to_unit_area(build())
        # bench/accuracy.py's first size: seed 1000, rotation seed 7
        pts, _ = cm.sample_on_mesh(mesh, n, seed=1000)
        face = sampled_faces(mesh, n, seed=1000)
        curved_face, sharp, open_ = edge_classes(mesh)
        d_sharp = distance_to_edges(pts, mesh.vertices, sharp, eps / 4) / eps
        d_open = distance_to_edges(pts, mesh.vertices, open_, eps / 4) / eps
        areas, walled, unfold = operator_rows(pts @ random_rotation(seed=7).T)
        ratio = areas * n
        print(f"\n{name}: area {areas.sum():.4f}  (N={n}, {sharp.shape[0]} sharp edges)")
        print(f"  {'region':<28} {'points':>6} {'share':>7} {'area':>7} {'of total':>8}")
        curved = curved_face[face]
        for lo, hi in itertools.pairwise(BANDS):
            band = (d_sharp >= lo) & ((d_sharp < hi) | (hi == math.inf)) & (d_open >= 3)
            print(row(f"flat, sharp edge {lo:g}-{hi:g} eps", band & ~curved, ratio, n))
            print(row(f"curved, sharp edge {lo:g}-{hi:g} eps", band & curved, ratio, n))
        print(row("open boundary < 3 eps", d_open < 3, ratio, n))
        print(row("operator: crease rows", unfold, ratio, n))
        print(row("operator: wall rows", walled, ratio, n))
        print(row("operator: plain rows", ~unfold & ~walled, ratio, n))
        print(row("all", np.ones(n, dtype=bool), ratio, n))


if __name__ == "__main__":
    main()
