"""Scan preparation: declared units and the support plane a part was scanned on.

Both run on the raw points before the Laplacian (``hks.pipeline``); the small
pieces and flying pixels a scan also carries are the business of
:mod:`hks.fragments`, statistical outliers that of :mod:`hks.cleaning`.

Units
    A scanner writes metres, a CAD export millimetres or inches.  With
    ``units`` declared the points are scaled to the canonical unit, the
    millimetre, before anything else, so a scan and a model uploaded in
    different units compare (every stored coordinate, the bbox and the poses of
    partial matching are then in millimetres; ``diagnostics["units"]`` says so).
    Undeclared, coordinates are analysed as they are.

Support plane
    A part scanned on a table comes with a large flat region under it.  The
    plane is found by RANSAC (seeded: deterministic) and removed only when it
    is a *support*, not a face of the part:

    1. its inliers (within ``1.5`` point spacings) are at least
       ``SUPPORT_MIN_FRACTION`` of the cloud, and what is left is at least
       ``SUPPORT_MIN_REST`` of it;
    2. the part (the largest connected cluster of the points off the plane:
       islands and specks elsewhere do not count) is on one side of it: at
       least 97 % of its points lie on the same side (a part's top face has
       the part below it, a middle face has points on both sides);
    3. it extends beyond the part's footprint: at least 60 % of its inliers
       lie outside the convex hull of the part's points projected onto it and
       more than 3 spacings from them, and they surround it (occupy at least
       270 of the 360 degrees around its footprint's centre).  A big flat face of the part itself is
       surrounded by the rest of the part in projection (its rims, the walls
       above it); a table reaches past the part on every side it was scanned.

    Points within 1.5 spacings of a removed plane go with it (the part's
    contact rim cannot be told from the table there).  What the rules cannot
    tell apart: a large flat face with the rest of the part standing in its
    middle (a flange's face around its hub) seen without any of its rims looks
    like a table; give ``remove_support_plane=false`` for such scans.  Measured
    (``bench/support_plane.py``, 2 instances of every generated family and a
    plate, 4 views from above each and the complete sampling): every table of 90
    scans removed, but a face of the part taken in 18 of the 90 scans without a
    table (flange 8 of 10, stepped shaft 3, L-bracket, hex nut, gear 2 each, box
    union 1; up to 90 % of the part's points; plates never): why the removal is
    off by default in the pipeline.

Isolated points
    A point farther than ISOLATED_SPACINGS spacings from its 8th nearest
    neighbour (a flying pixel, speckle) is dropped before the Laplacian: it
    samples no surface, and its huge Voronoi area would inflate the spacing
    (and the heat time) of the whole cloud.  Islands of more points are the
    business of :mod:`hks.fragments`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial import Delaunay, QhullError, cKDTree

Units = Literal["mm", "m", "in"]
CANONICAL_UNIT = "mm"
#: millimetres per declared unit
UNIT_SCALE: dict[str, float] = {"mm": 1.0, "m": 1000.0, "in": 25.4}

SUPPORT_MIN_FRACTION = 0.1
SUPPORT_MIN_REST = 0.05
SUPPORT_ONE_SIDE = 0.97
SUPPORT_OUTSIDE_FRACTION = 0.6
SUPPORT_TOLERANCE_SPACINGS = 1.5
SUPPORT_OUTSIDE_SPACINGS = 3.0
SUPPORT_MIN_COVERAGE_DEG = 270.0
#: a point farther than this many spacings from its ISOLATED_NEIGHBORS-th neighbour
#: samples no surface with the others: a flying pixel
ISOLATED_SPACINGS = 10.0
ISOLATED_NEIGHBORS = 8
RANSAC_ITERATIONS = 256
#: RANSAC scores planes on at most this many points (evenly strided)
RANSAC_SAMPLE = 20_000


def to_canonical_units(points: np.ndarray, units: str | None) -> tuple[np.ndarray, float]:
    """Points in millimetres and the factor applied (1 when ``units`` is None)."""
    if units is None:
        return points, 1.0
    if units not in UNIT_SCALE:
        raise ValueError(f"unknown units {units!r}; use one of {', '.join(UNIT_SCALE)}")
    factor = UNIT_SCALE[units]
    return (np.asarray(points, dtype=np.float64) * factor if factor != 1.0 else points), factor


@dataclass(frozen=True)
class SupportPlane:
    """A support plane found in a scan (``removed``) or why none was.

    Attributes
    ----------
    removed : ndarray of shape (n,), bool
        Points removed with the plane (all False when none was).
    normal : ndarray of shape (3,) or None
        Unit normal pointing to the part's side.
    offset : float
        ``normal @ x + offset = 0`` on the plane.
    reason : str
        A sentence for the diagnostics.
    """

    removed: np.ndarray
    normal: np.ndarray | None
    offset: float
    reason: str

    @property
    def n_removed(self) -> int:
        return int(np.count_nonzero(self.removed))

    def as_dict(self) -> dict[str, object]:
        return {
            "removed_points": self.n_removed,
            "normal": None if self.normal is None else [float(v) for v in self.normal],
            "reason": self.reason,
        }


def find_support_plane(points: np.ndarray, spacing: float, *, seed: int = 0) -> SupportPlane:
    """The support plane of a scan under the rules of this module, if any."""
    pts = np.asarray(points, dtype=np.float64)
    n = pts.shape[0]
    none = np.zeros(n, dtype=bool)
    if n < 50 or not (spacing > 0 and math.isfinite(spacing)):
        return SupportPlane(none, None, 0.0, "too few points to look for a support plane")
    tol = SUPPORT_TOLERANCE_SPACINGS * spacing
    sample = pts[:: max(1, n // RANSAC_SAMPLE)]
    rng = np.random.default_rng(seed)
    best_count, best = 0, None
    tri = rng.integers(0, sample.shape[0], size=(RANSAC_ITERATIONS, 3))
    a, b, c = sample[tri[:, 0]], sample[tri[:, 1]], sample[tri[:, 2]]
    nrm = np.cross(b - a, c - a)
    length = np.linalg.norm(nrm, axis=1)
    for i in np.flatnonzero(length > 1e-12 * max(float(np.ptp(sample)), 1e-300) ** 2).tolist():
        nv = nrm[i] / length[i]
        count = int(np.count_nonzero(np.abs((sample - a[i]) @ nv) < tol))
        if count > best_count:
            best_count, best = count, (nv, float(-(nv @ a[i])))
    if best is None or best_count < SUPPORT_MIN_FRACTION * sample.shape[0]:
        return SupportPlane(none, None, 0.0, "no plane holds enough of the points")
    nv, d0 = best
    # least-squares refit on the inliers of the best plane (one step)
    dist = pts @ nv + d0
    inl = np.abs(dist) < tol
    q = pts[inl]
    cq = q.mean(axis=0)
    _, v = np.linalg.eigh((q - cq).T @ (q - cq))
    nv = v[:, 0] * (1.0 if float(v[:, 0] @ nv) >= 0 else -1.0)
    d0 = float(-(nv @ cq))
    dist = pts @ nv + d0
    inl = np.abs(dist) < tol
    rest = ~inl
    n_in, n_rest = int(inl.sum()), int(rest.sum())
    if n_in < SUPPORT_MIN_FRACTION * n or n_rest < SUPPORT_MIN_REST * n:
        return SupportPlane(none, None, 0.0, "the largest plane is the whole scan or too small")
    part_idx = _largest_cluster(pts[rest], 2.5 * spacing)
    rest_pts = pts[rest][part_idx]
    rest_dist = dist[rest][part_idx]
    above = float(np.mean(rest_dist > 0))
    side = 1.0 if above >= 0.5 else -1.0
    if max(above, 1.0 - above) < SUPPORT_ONE_SIDE:
        return SupportPlane(none, None, 0.0, "the largest plane has the part on both sides")
    # in-plane coordinates
    e1 = np.cross(nv, [1.0, 0.0, 0.0] if abs(nv[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(nv, e1)
    uv_in = np.column_stack([pts[inl] @ e1, pts[inl] @ e2])
    part = rest_pts[:: max(1, rest_pts.shape[0] // 5000)]
    uv_part = np.column_stack([part @ e1, part @ e2])
    far = cKDTree(uv_part).query(uv_in)[0] > SUPPORT_OUTSIDE_SPACINGS * spacing
    try:
        outside_hull = Delaunay(uv_part).find_simplex(uv_in) < 0
    except QhullError:  # the part projects onto a line: everything off it is outside
        outside_hull = np.ones(uv_in.shape[0], dtype=bool)
    beyond = far & outside_hull
    outside = float(np.mean(beyond))
    # a table surrounds the part; a part's own face beside the rest of it (the base
    # of an L-bracket) lies on one side of it
    rel = uv_in[beyond] - uv_part.mean(axis=0)
    bins = np.unique(np.floor((np.arctan2(rel[:, 1], rel[:, 0]) + math.pi) / (2 * math.pi) * 36))
    coverage = 10.0 * bins.size
    if coverage < SUPPORT_MIN_COVERAGE_DEG:
        return SupportPlane(
            none,
            None,
            0.0,
            f"the largest plane reaches beyond the part on {coverage:.0f} degrees only "
            "(a support surrounds it): a face of the part",
        )
    if outside < SUPPORT_OUTSIDE_FRACTION:
        return SupportPlane(
            none,
            None,
            0.0,
            f"the largest plane stays within the part's footprint ({outside:.0%} outside): "
            "a face of the part",
        )
    return SupportPlane(
        inl,
        nv * side,
        d0 * side,
        f"removed a support plane of {n_in} points ({outside:.0%} of it beyond the part)",
    )


def _largest_cluster(points: np.ndarray, radius: float) -> np.ndarray:
    """Indices of the largest connected cluster of ``points`` (pairs closer than ``radius``)."""
    from scipy import sparse
    from scipy.sparse import csgraph

    m = points.shape[0]
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    g = sparse.coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), (m, m))
    _, lab = csgraph.connected_components(g, directed=False)
    return np.flatnonzero(lab == int(np.argmax(np.bincount(lab))))


def isolated_points(points: np.ndarray, spacing: float) -> np.ndarray:
    """Mask of the points farther than ISOLATED_SPACINGS ``spacing`` from their
    ISOLATED_NEIGHBORS-th nearest neighbour."""
    pts = np.asarray(points, dtype=np.float64)
    k = min(ISOLATED_NEIGHBORS, pts.shape[0] - 1)
    if k < 1 or not spacing > 0:
        return np.zeros(pts.shape[0], dtype=bool)
    d, _ = cKDTree(pts).query(pts, k=k + 1, workers=-1)
    return np.asarray(d[:, k] > ISOLATED_SPACINGS * spacing)
