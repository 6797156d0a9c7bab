"""The small-time HKS of feature points on a grid of times shared by every cloud."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from scipy import sparse, special
from scipy.spatial import cKDTree

from .errors import HKSError

if TYPE_CHECKING:
    pass


# small times live on a fixed absolute grid t = 2**(j/4) shared by every cloud, so
# that any two feature sets can be compared on the exponents both resolve
SMALL_T_STEPS_PER_OCTAVE = 4
# resolved small times, in units of the operator's kernel time (below ~4 the
# heat kernel is the Gaussian of the operator itself) ...
SMALL_T_MIN_KERNEL_TIMES = 4.0
SMALL_T_MAX_KERNEL_TIMES = 64.0
# ... and of the area: above A/150 heat reaches across a typical part
SMALL_T_MAX_AREA_FRACTION = 1.0 / 150.0


def small_time_grid(kernel_t: float, area: float) -> np.ndarray:
    """Exponents ``j`` of the small times ``2 ** (j / 4)`` a cloud resolves.

    From ``4 t_kernel`` (the operator's own Gaussian no longer dominates) to
    ``min(64 t_kernel, A / 150)`` (heat stays local and the diffusion stays cheap).

    Returns
    -------
    exponents : ndarray of shape (g,), int64
        Possibly empty when the sampling is too coarse for local scales.
    """
    lo = SMALL_T_MIN_KERNEL_TIMES * kernel_t
    hi = min(SMALL_T_MAX_KERNEL_TIMES * kernel_t, SMALL_T_MAX_AREA_FRACTION * area)
    if not (lo > 0 and hi > 0 and math.isfinite(lo) and math.isfinite(hi)):
        return np.zeros(0, dtype=np.int64)
    q = SMALL_T_STEPS_PER_OCTAVE
    return np.arange(
        math.ceil(q * math.log2(lo)), math.floor(q * math.log2(hi)) + 1, dtype=np.int64
    )


def small_time_signature(
    L: sparse.spmatrix,
    mass: np.ndarray,
    centers: np.ndarray,
    times: np.ndarray,
    *,
    points: np.ndarray | None = None,
    tol: float = 1e-10,
) -> np.ndarray:
    """Exact HKS at small times by heat diffusion from each centre.

    ``h_t(x) = [exp(-t S)]_xx / m_x`` with ``S = M^-1/2 L M^-1/2``, applied to
    the indicator columns of the centres: no eigenpair truncation, so scales far
    below ``4 ln10 / lambda_k`` (where the spectral HKS only shows the band
    limit) are resolved.  With ``points`` the diffusion runs on the points
    within ``8 sqrt(t_max)`` of a centre (the heat beyond is below 1e-6), which
    bounds the cost on large clouds.

    ``exp(-t S)`` is the Chebyshev series ``e^-a (I_0(a) + 2 sum_k (-1)^k I_k(a)
    T_k(Y))`` with ``Y = 2 S / b - I`` and ``a = t b / 2``, ``b`` a Gershgorin
    bound on ``S``'s spectrum (Tal-Ezer & Kosloff 1984): one three-term
    recurrence serves every time at once and only the centres' rows are read, so
    the cost is one sparse product per term (~40 terms at ``t = A / 150``),
    ~20 times less than ``expm_multiply`` per time (measured: 64 centres on
    5k points, 8 times, 0.26 s instead of 3.0 s; the two agree to 1e-6).

    Parameters
    ----------
    L : sparse matrix of shape (n, n)
    mass : ndarray of shape (n,)
    centers : ndarray of shape (m,), int
    times : ndarray of shape (g,)
        Ascending, positive.
    points : ndarray of shape (n, 3), optional
    tol : float
        Relative truncation of the series.

    Returns
    -------
    ndarray of shape (m, g)
        ``log(4 pi t h_t(x))``: 0 on a flat region, positive at convex corners.
    """
    t = np.asarray(times, dtype=np.float64).ravel()
    c = np.asarray(centers, dtype=np.int64).ravel()
    if t.size == 0 or c.size == 0:
        return np.zeros((c.size, t.size))
    if np.any(t <= 0) or np.any(np.diff(t) <= 0):
        raise HKSError("times must be positive and ascending")
    m = np.asarray(mass, dtype=np.float64)
    sub = np.arange(m.shape[0])
    if points is not None:
        tree = cKDTree(points)
        near = tree.query_ball_point(points[c], r=8.0 * math.sqrt(t[-1]))
        sub = np.unique(np.concatenate([np.asarray(x, dtype=np.int64) for x in near] + [c]))
    pos = np.searchsorted(sub, c)
    cols = np.arange(c.shape[0])
    d = 1.0 / np.sqrt(m[sub])
    Lc = sparse.csr_matrix(L)[sub][:, sub]
    S = (sparse.diags(d) @ Lc @ sparse.diags(d)).tocsr()
    b = float(np.abs(S).sum(axis=1).max())
    if not b > 0:
        raise HKSError("the operator is zero")
    Y = (S * (2.0 / b) - sparse.identity(S.shape[0], format="csr")).tocsr()
    a = t * (0.5 * b)
    n_terms = 1
    while special.ive(n_terms, a[-1]) > tol * special.ive(0, a[-1]):
        n_terms += 1
    prev = np.zeros((S.shape[0], c.shape[0]))
    prev[pos, cols] = 1.0
    acc = np.outer(np.ones(c.shape[0]), special.ive(0, a))
    cur = np.asarray(Y @ prev)
    acc -= 2.0 * np.outer(cur[pos, cols], special.ive(1, a))
    for k in range(2, n_terms + 1):
        prev, cur = cur, np.asarray(2.0 * (Y @ cur) - prev)
        acc += (2.0 * (-1.0) ** k) * np.outer(cur[pos, cols], special.ive(k, a))
    h = acc / m[c][:, None]
    return np.log(np.maximum(4.0 * math.pi * t[None, :] * h, np.finfo(np.float64).tiny))
