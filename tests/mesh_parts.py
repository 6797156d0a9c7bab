"""An exact part for the mesh tests: a box, as triangles and as uniform surface samples."""

from __future__ import annotations

import struct

import numpy as np

BOX = (1.0, 0.6, 0.4)


def box_mesh(
    dx: float = BOX[0], dy: float = BOX[1], dz: float = BOX[2]
) -> tuple[np.ndarray, np.ndarray]:
    """8 vertices, 12 outward triangles (long ones: what a CAD export gives)."""
    v = np.array([[x, y, z] for x in (0, dx) for y in (0, dy) for z in (0, dz)], dtype=float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return v, np.array(f, dtype=np.int64)


def box_samples(
    n: int, seed: int, dx: float = BOX[0], dy: float = BOX[1], dz: float = BOX[2]
) -> np.ndarray:
    """``n`` area-uniform random points on the box's surface (a simulated scan)."""
    rng = np.random.default_rng(seed)
    dims = np.array([dx, dy, dz])
    area = np.array([dy * dz, dy * dz, dx * dz, dx * dz, dx * dy, dx * dy])
    face = rng.choice(6, n, p=area / area.sum())
    u = rng.random((n, 2))
    pts = np.zeros((n, 3))
    for k in range(6):
        sel = face == k
        axis, side = k // 2, k % 2
        a, b = (i for i in range(3) if i != axis)
        pts[sel, axis] = side * dims[axis]
        pts[sel, a] = u[sel, 0] * dims[a]
        pts[sel, b] = u[sel, 1] * dims[b]
    return pts


def binary_stl_bytes(v: np.ndarray, f: np.ndarray) -> bytes:
    out = bytearray(b"solid written by the hks tests".ljust(80, b" "))
    out += struct.pack("<I", len(f))
    for tri in f:
        a, b, c = v[tri]
        n = np.cross(b - a, c - a)
        out += struct.pack("<12fH", *(n / np.linalg.norm(n)), *a, *b, *c, 0)
    return bytes(out)


def relative_errors(values: np.ndarray, reference: np.ndarray, k: int = 30) -> np.ndarray:
    """Relative error of the ``k`` smallest non-zero eigenvalues."""
    a = np.sort(values)[1 : k + 1]
    b = np.sort(reference)[1 : k + 1]
    return np.abs(a - b) / b
