"""Scan simulation: what a scanner makes of a part (partial views, plane cuts, poses).

Every function is seeded, so a scan is reproducible.
"""

from __future__ import annotations

import numpy as np


def random_rotation(seed: int | np.random.Generator = 0) -> np.ndarray:
    """A uniformly random rotation matrix of shape (3, 3), det +1 (``seed``: an int, or a
    generator to draw from)."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def plane_cut(points: np.ndarray, fraction: float, *, seed: int = 0) -> np.ndarray:
    """Remove ``fraction`` of the points on one side of a random plane (a partial scan)."""
    rng = np.random.default_rng(seed)
    d = rng.standard_normal(3)
    s = points @ (d / np.linalg.norm(d))
    return points[s > np.quantile(s, fraction)]


def limited_view(points: np.ndarray, *, seed: int = 0, keep_above: float = -0.3) -> np.ndarray:
    """Points seen from one side: ``x > keep_above`` in units of the half-extent along a
    random direction (``-0.3`` keeps about 65 % of a box)."""
    rng = np.random.default_rng(seed)
    d = rng.standard_normal(3)
    s = points @ (d / np.linalg.norm(d))
    mid, half = 0.5 * (s.max() + s.min()), 0.5 * float(np.ptp(s))
    return points[(s - mid) / half > keep_above]


def add_noise(points: np.ndarray, sigma: float, *, seed: int = 0) -> np.ndarray:
    """Isotropic Gaussian noise of standard deviation ``sigma`` (in the points' units)."""
    return points + np.random.default_rng(seed).normal(0.0, sigma, points.shape)
