"""Seeded samplings of analytic shapes, with their ground truth (areas, the sphere's
spectrum): for tests, studies and benches.

Every sampler draws points uniformly by area from ``numpy.random.default_rng(seed)``
and returns an ndarray of shape (n, 3).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np


def sphere(n: int, *, radius: float = 1.0, seed: int = 0) -> np.ndarray:
    """Uniform points on a sphere (area ``4 pi r^2``; eigenvalues ``l(l+1)/r^2``)."""
    x = np.random.default_rng(seed).standard_normal((n, 3))
    return radius * x / np.linalg.norm(x, axis=1, keepdims=True)


def box(
    n: int, *, size: tuple[float, float, float] = (2.0, 2.0, 2.0), noise: float = 0.0, seed: int = 0
) -> np.ndarray:
    """Uniform points on the surface of an axis-aligned box centred at 0, sharp edges."""
    rng = np.random.default_rng(seed)
    a, b, c = (float(s) for s in size)
    faces = np.array([b * c, b * c, a * c, a * c, a * b, a * b])
    f = rng.choice(6, size=n, p=faces / faces.sum())
    uv = rng.random((n, 2)) - 0.5
    pts = np.empty((n, 3))
    half = np.array([a, b, c]) / 2
    for axis in range(3):
        others = [i for i in range(3) if i != axis]
        for sign_i, sign in enumerate((-1.0, 1.0)):
            sel = f == 2 * axis + sign_i
            pts[sel, axis] = sign * half[axis]
            pts[sel, others[0]] = uv[sel, 0] * 2 * half[others[0]]
            pts[sel, others[1]] = uv[sel, 1] * 2 * half[others[1]]
    if noise > 0:
        pts += rng.normal(scale=noise, size=pts.shape)
    return pts


def cube(n: int, *, edge: float = 2.0, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    """Uniform points on a cube's surface (area ``6 edge^2``), optional Gaussian noise."""
    return box(n, size=(edge, edge, edge), noise=noise, seed=seed)


def torus(n: int, *, major: float = 1.0, minor: float = 0.35, seed: int = 0) -> np.ndarray:
    """Uniform-by-area points on a torus (rejection sampling on the tube angle)."""
    return torus_tube(
        np.random.default_rng(seed), n, major=major, minor=minor, batch=lambda _: 2 * n
    )


def torus_tube(
    rng: np.random.Generator,
    n: int,
    *,
    major: float,
    minor: float,
    sweep: float = 2 * math.pi,
    batch: Callable[[int], int] | None = None,
) -> np.ndarray:
    """``n`` points uniform by area on the tube of radius ``minor`` around the circle of
    radius ``major`` (xy plane), for angles ``[0, sweep]``: the one torus sampler.

    Rejection on the tube angle ``v`` (the area element is ``R + r cos v``), in
    rounds of ``batch(missing)`` candidates (default ``2 * missing + 16``).
    """
    R, r = major, minor
    size = batch or (lambda missing: 2 * missing + 16)
    out: list[np.ndarray] = []
    have = 0
    while have < n:
        m = size(n - have)
        u = rng.random(m) * sweep
        v = rng.random(m) * 2 * math.pi
        keep = rng.random(m) < (R + r * np.cos(v)) / (R + r)
        u, v = u[keep], v[keep]
        rho = R + r * np.cos(v)
        out.append(np.column_stack([rho * np.cos(u), rho * np.sin(u), r * np.sin(v)]))
        have += u.size
    return np.concatenate(out)[:n] if out else np.zeros((0, 3))


def cylinder(n: int, *, radius: float = 0.5, height: float = 2.0, seed: int = 0) -> np.ndarray:
    """Closed cylinder (side and both caps), uniform by area."""
    rng = np.random.default_rng(seed)
    side = 2 * np.pi * radius * height
    cap = np.pi * radius**2
    which = rng.choice(3, size=n, p=np.array([side, cap, cap]) / (side + 2 * cap))
    pts = np.empty((n, 3))
    s = which == 0
    th = rng.random(s.sum()) * 2 * np.pi
    pts[s] = np.stack(
        [radius * np.cos(th), radius * np.sin(th), (rng.random(s.sum()) - 0.5) * height], axis=1
    )
    for idx, z in ((1, -height / 2), (2, height / 2)):
        c = which == idx
        r = radius * np.sqrt(rng.random(c.sum()))
        th = rng.random(c.sum()) * 2 * np.pi
        pts[c] = np.stack([r * np.cos(th), r * np.sin(th), np.full(c.sum(), z)], axis=1)
    return pts


SPHERE_EIGENVALUES = np.concatenate([[l * (l + 1.0)] * (2 * l + 1) for l in range(0, 30)])
"""Eigenvalues of the unit sphere, ``l(l+1)`` with multiplicity ``2l+1``, ascending."""
