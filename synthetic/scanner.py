"""What a scanner sees of a part: single views, tables, islands, speckle, poses.

Used by ``bench/scans.py`` and the tests of scans in pieces (plane cuts and
limited views are in :mod:`synthetic.scans`).  Every function is seeded
and returns new arrays.

* :func:`single_view`: the points visible from one direction (Open3D's hidden
  point removal, Katz et al. 2007, from a camera 3 diagonals away), thinned by
  the angle of incidence (a point is kept with probability ``|cos|`` of the
  angle between its normal and the ray), with Gaussian noise;
* :func:`add_table`: the plane under the part (a disk larger than its footprint,
  at its lowest point along a direction), sampled at the scan's density;
* :func:`add_outliers`: uniform points in the bounding box (scanner speckle);
* :func:`add_islands`: small patches of a few dozen points beside the part
  (fragments of a fixture, reflections), and flying pixels;
* :func:`random_pose`: a random rotation and translation.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from .scans import random_rotation


def diagonal(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.ptp(points, axis=0)))


def random_pose(rng: np.random.Generator, scale: float = 5.0) -> np.ndarray:
    """A 4x4 rigid transform: random rotation, translation uniform in +-scale."""
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = rng.uniform(-scale, scale, 3)
    return T


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return np.asarray(points) @ T[:3, :3].T + T[:3, 3]


def random_direction(rng: np.random.Generator) -> np.ndarray:
    d = rng.standard_normal(3)
    return d / np.linalg.norm(d)


def _normals(points: np.ndarray, k: int = 12) -> np.ndarray:
    _, nb = cKDTree(points).query(points, k=min(k, points.shape[0]))
    Q = points[nb] - points[nb].mean(axis=1, keepdims=True)
    return np.linalg.eigh(np.einsum("nki,nkj->nij", Q, Q))[1][:, :, 0]


def visible(points: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Indices of the points seen from far along ``direction`` (hidden point removal)."""
    import open3d as o3d

    c = points.mean(axis=0)
    diag = diagonal(points)
    camera = c + 3.0 * diag * np.asarray(direction, dtype=np.float64)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    _, idx = pc.hidden_point_removal(camera.tolist(), 300.0 * diag)
    return np.sort(np.asarray(idx, dtype=np.int64))


def single_view(
    surface: np.ndarray,
    direction: np.ndarray,
    rng: np.random.Generator,
    *,
    noise: float = 0.002,
    incidence: bool = True,
) -> np.ndarray:
    """The scan of a densely sampled ``surface`` from ``direction``.

    ``noise`` is the Gaussian sigma as a fraction of the surface's diagonal.
    """
    idx = visible(surface, direction)
    pts = surface[idx]
    if incidence and pts.shape[0] > 12:
        nrm = _normals(pts)
        cos = np.abs(nrm @ np.asarray(direction))
        pts = pts[rng.random(pts.shape[0]) < np.clip(cos, 0.05, 1.0)]
    if noise > 0:
        pts = pts + rng.normal(0.0, noise * diagonal(surface), pts.shape)
    return pts


def spacing_of(points: np.ndarray) -> float:
    d, _ = cKDTree(points).query(points[:: max(1, points.shape[0] // 2000)], k=2)
    return float(np.median(d[:, 1]))


def add_table(
    points: np.ndarray,
    up: np.ndarray,
    rng: np.random.Generator,
    *,
    extent: float = 1.3,
    sparsity: float = 2.0,
) -> np.ndarray:
    """The part on a table: a disk under it (normal ``up``), ``extent`` times the
    part's radius, at ``sparsity`` times the scan's spacing (seen at a grazing
    angle), slightly below the lowest point."""
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    h = points @ up
    c = points.mean(axis=0)
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    radius = extent * 0.5 * diagonal(points)
    s = spacing_of(points)
    n = int(math.pi * radius**2 / (sparsity * s) ** 2)
    r = radius * np.sqrt(rng.random(n))
    th = rng.random(n) * 2 * math.pi
    base = c + (float(h.min()) - float(c @ up) - 0.5 * s) * up
    table = base + (r * np.cos(th))[:, None] * e1 + (r * np.sin(th))[:, None] * e2
    table += rng.normal(0.0, 0.1 * s, table.shape)
    # the table is hidden under the part: drop table points under its footprint
    uv_part = np.column_stack([points @ e1, points @ e2])
    uv_t = np.column_stack([table @ e1, table @ e2])
    hidden = cKDTree(uv_part).query(uv_t)[0] < 2.0 * s
    return np.vstack([points, table[~hidden]])


def add_outliers(points: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    lo, hi = points.min(axis=0), points.max(axis=0)
    m = round(fraction * points.shape[0])
    return np.vstack([points, lo + rng.random((m, 3)) * (hi - lo)])


def add_islands(
    points: np.ndarray,
    rng: np.random.Generator,
    *,
    n_islands: int = 50,
    sizes: tuple[int, int] = (15, 60),
    n_flying: int = 100,
) -> np.ndarray:
    """``n_islands`` flat patches of ``sizes`` points at the scan's spacing, each a
    few spacings to half a diagonal off the part, plus ``n_flying`` single points."""
    s = spacing_of(points)
    diag = diagonal(points)
    c = points.mean(axis=0)
    out = [points]
    for _ in range(n_islands):
        m = int(rng.integers(sizes[0], sizes[1] + 1))
        centre = c + random_direction(rng) * (0.5 * diag + rng.uniform(0.05, 0.5) * diag)
        nrm = random_direction(rng)
        e1 = np.cross(nrm, random_direction(rng))
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(nrm, e1)
        radius = s * math.sqrt(m / math.pi)
        r = radius * np.sqrt(rng.random(m))
        th = rng.random(m) * 2 * math.pi
        out.append(centre + (r * np.cos(th))[:, None] * e1 + (r * np.sin(th))[:, None] * e2)
    if n_flying:
        out.append(c + rng.normal(0.0, 0.6 * diag, (n_flying, 3)))
    return np.vstack(out)
