"""Sub-sample positions of HKS maxima: an HKS peak fit fused with the sharp
features of the surface (see the comment below for the method and its accuracy)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from .errors import HKSError
from .neighbors import neighborhood_pca

if TYPE_CHECKING:  # the pipeline does not import this module; avoid the cycle at run time
    pass


# --- sub-sample positions of maxima -------------------------------------------------
#
# A maximum found on the graph is a *sample*: on a cube of edge 2 with 10k random
# points and noise sigma = 0.02, the nearest sample to some corner is more than
# 0.06 away in most draws, so no sample-level answer is within 3 % of the edge
# reliably (the graph maxima's worst corner: 0.076 on average over 10 seeds, 0.101
# at most; bench/matching.py).  The refined position combines two estimates whose
# errors are independent:
#
# 1. *HKS peak fit* ``c_h``: least squares of a quadratic peak over the raw HKS of
#    the basin's points within FIT_RADIUS spacings, its apex (see _peak_fit for
#    the isotropic / anisotropic choice).  At large t the peak is extremely flat
#    (the cube's HKS changes by 0.2 % within 0.4 of a corner) and the discrete
#    Laplacian's sampling noise perturbs it smoothly, so the field's own maximum is
#    off the corner by ~0.02-0.05: worst corner 0.037 on average, 0.049 at most.
#    Graph smoothing before the fit made it worse (0.05-0.08: the averaging
#    windows are lopsided near a corner); the exact small-time HKS was far noisier.
# 2. *Feature snap* ``x_q``: the point minimising the quadric error
#    ``sum_i w_i (n_i . (x - p_i))^2`` of the tangent planes of the basin's points
#    within SNAP_RADIUS spacings of ``c_h`` (the vertex placement of dual
#    contouring, Ju et al. 2002, and of Kobbelt et al.'s extended marching cubes,
#    exact at sharp corners and edges).  PCA normals of the flatter half of the
#    points (the others straddle an edge and their planes chamfer it), Cauchy
#    reweighted by their plane residual.  The eigenvectors of ``sum w n n^T`` say
#    what the geometry pins: three at a corner, two across an edge; it counts as
#    sharp only if SHARP_QUANTILE of the planes pass within SHARP_RESIDUAL noise
#    levels of ``x_q`` (on a smooth cap -- a large fillet, an ellipsoid's tip --
#    they do not, and ``x_q`` is off the surface, near the centre of curvature or
#    the virtual sharp corner).  Alone: 0.028 mean, 0.036 max on the cube.
#
# The patch of the snap is taken twice: around ``c_h``, then around the point
# where its planes meet (a patch centred 2-5 spacings off a corner holds one
# face far more than the others and its planes fail the sharpness test).
# Sharp corner: ``x_q`` alone; sharp edge: the mean of ``c_h`` and ``x_q`` across
# the edge, ``c_h`` along it.  Measured on the 8 persistent maxima at the
# large-t scale, distance to the nearest corner of the cube of edge 2 (the
# noisy cubes of tests/core/test_persistence.py, the clean ones of the
# service's test_persistent_maxima_at_cube_corners, n_eigenpairs=40):
#
# ============================  =====================  =====================
# cloud (seeds)                  fused mean (before)    x_q alone, recentred
# ============================  =====================  =====================
# 1 % noise, 10k (0-9)           0.015, max 0.031       0.018, max 0.037
# clean, 2.5k (0-9, 11, 13)      0.129, max 0.233       0.002, max 0.008
# clean, 10k (0-9)               0.026, max 0.076       0.001, max 0.004
# ============================  =====================  =====================
#
# On the clean cube the crease rows (``hks.creases``) make the HKS peak fit
# far worse (2.5k points: ``c_h`` 0.26 on average, 0.50 at most, against 0.11
# and 0.20 on the operator before them, seeds 0-3 and 11): the field falls by
# 0.1 % over 0.3 from a corner and its sampling noise there rose from 0.03 % to
# 0.05 % of the value, while ``x_q`` stays within 0.05 (0.011 on average).
# The noisy cubes find no crease, and there the mean was slightly better
# (0.031 against 0.037 at worst); one rule for both keeps the fusion free of a
# noise threshold.  Every clean corner (96 at 2.5k, 80 at 10k) and noisy one
# is classified "corner".
#
# Smooth: ``c_h`` moved along the normal onto a quadratic fit of the surface
# (the peak fit does not resolve the normal direction): the tips of an
# ellipsoid 2 x 1 x 1 to 0.01 (samples 0.015, the fit alone 0.05), the rounded
# corners of a box with fillet radius 0.5 to 0.03 (samples 0.045).
# Limitation: at 1 % noise a fillet of radius below ~5 spacings passes for a
# sharp corner, and the position lies between the rounded tip and the virtual
# corner (fillet 0.25 = 5 spacings: 0.08 from the tip with the mean, samples
# 0.04; not measured again with x_q alone, which lies nearer the virtual
# corner).  With too few points to fit (a basin of a few points) the position
# is the sample.

FIT_RADIUS = 6.0
SNAP_RADIUS = 10.0
SNAP_NORMAL_NEIGHBORS = 24
SNAP_RANK_RATIO = 0.3
SNAP_MAX_GAP = 3.0
SHARP_RESIDUAL = 4.0
SHARP_QUANTILE = 0.9
ISOTROPY_RATIO = 0.5
SURFACE_NEIGHBORS = 40
MIN_FIT_POINTS = 10
# the sharpness test's and the reweighting's floor, in spacings: on a clean
# cube the planes' leaning normals near the edges miss the corner by 0.1-0.2
# spacings (with 0.1, 27 of 96 clean corners failed the test, with 0.2 one)
SHARP_FLOOR = 0.2

SNAP_KINDS = ("sample", "fit", "surface", "edge", "corner")
"""``kind`` of a refined maximum by its snap rank (0 = HKS fit only, ...).

``"sample"``: not refined (too few points); ``"fit"``: the HKS peak fit alone;
``"surface"``, ``"edge"``, ``"corner"``: the geometry pinned 1, 2 or 3 directions.
"""


def _peak_fit(X: np.ndarray, h: np.ndarray, x0: np.ndarray, radius: float) -> np.ndarray | None:
    """Apex of a least-squares quadratic peak through ``(X, h)``, or None.

    Coordinates are centred at ``x0`` and scaled by ``radius``, values
    standardised, so the conditioning does not depend on units.  First the full
    quadratic ``a + b.d + d^T Q d`` (10 coefficients); when its curvatures (the
    eigenvalues of ``Q``) agree within ISOTROPY_RATIO, the isotropic
    ``a + b.d + g |d|^2`` (5 coefficients, half the variance) is used instead: at
    a cube's corner the peak is isotropic by symmetry and the full fit doubled
    the worst error (0.087 against 0.047), while along the short edge of a plate
    (2 x 2 x 0.3) the field is a ridge, the isotropic apex slid 0.15 along it and
    the full fit's stayed within 0.011.  Directions of weak curvature (below
    ISOTROPY_RATIO of the strongest) are not moved along: along them the apex
    is ill-determined (stepping along curvatures down to a quarter of that let a
    noisy corner's apex jump 0.19).  ``None`` when the fit is not a peak or its
    apex leaves the ball.
    """
    d = (X - x0) / radius
    sd = float(h.std())
    if not sd > 0 or d.shape[0] < MIN_FIT_POINTS:
        return None
    y = (h - h.mean()) / sd
    u, v, w = d.T
    A = np.column_stack([np.ones(d.shape[0]), u, v, w, u * u, v * v, w * w, u * v, u * w, v * w])
    co = np.linalg.lstsq(A, y, rcond=1e-6)[0]
    Q = np.array(
        [
            [co[4], co[7] / 2, co[8] / 2],
            [co[7] / 2, co[5], co[9] / 2],
            [co[8] / 2, co[9] / 2, co[6]],
        ]
    )
    q, E = np.linalg.eigh(Q)  # ascending: q[0] is the strongest downward curvature
    if not q[0] < 0:
        return None
    if q[2] <= ISOTROPY_RATIO * q[0]:  # all three within the ratio: isotropic
        Ai = np.column_stack([A[:, :4], np.einsum("ij,ij->i", d, d)])
        ci = np.linalg.lstsq(Ai, y, rcond=None)[0]
        if not ci[4] < 0:
            return None
        c = -ci[1:4] / (2.0 * ci[4])
    else:
        b = co[1:4]
        strong = q < ISOTROPY_RATIO * q[0]
        c = E[:, strong] @ (-(E[:, strong].T @ b) / (2.0 * q[strong]))
    if not float(np.linalg.norm(c)) <= 1.0:
        return None
    return np.asarray(x0 + radius * c)


def _patch_normals(
    points: np.ndarray, tree: cKDTree, idx: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA normal, planarity (smallest / middle eigenvalue) and normal spread of points."""
    k = min(int(k), points.shape[0] - 1)
    _, nb = tree.query(points[idx], k=k + 1)
    ev, vecs = neighborhood_pca(points, nb)
    with np.errstate(divide="ignore", invalid="ignore"):
        planarity = np.where(ev[:, 1] > 0, ev[:, 0] / ev[:, 1], np.inf)
    return vecs[:, :, 0], planarity, np.sqrt(np.maximum(ev[:, 0], 0.0))


def _quadric_directions(
    X: np.ndarray, N: np.ndarray, w: np.ndarray, x0: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigenpairs of ``sum w n n^T`` (descending) and ``sum w n n^T (p - x0)``."""
    A = (N * w[:, None]).T @ N / w.sum()
    b = (N * w[:, None]).T @ np.einsum("ij,ij->i", N, X - x0) / w.sum()
    ev, V = np.linalg.eigh(A)
    return ev[::-1], V[:, ::-1], b


def _surface_point(points: np.ndarray, tree: cKDTree, x: np.ndarray, k: int) -> np.ndarray:
    """``x`` moved along the local normal onto a quadratic fit of its ``k`` nearest samples.

    The height ``w(u, v)`` over the PCA plane of the neighbours is fitted by least
    squares (a plane when there are too few points for the quadratic) and ``x``
    keeps its tangential coordinates.
    """
    k = min(int(k), points.shape[0])
    _, nb = tree.query(x, k=k)
    nb = np.atleast_1d(nb)
    Q = points[nb]
    mu = Q.mean(axis=0)
    frame = neighborhood_pca(points, nb[None, :])[1][0][:, ::-1]  # u, v (tangent), w (normal)
    uvw = (Q - mu) @ frame
    u, v = uvw[:, 0], uvw[:, 1]
    cols = [np.ones(k), u, v]
    if k >= 12:
        cols += [u * u, u * v, v * v]
    A = np.column_stack(cols)
    coef = np.linalg.lstsq(A, uvw[:, 2], rcond=None)[0]
    xu, xv = (x - mu) @ frame[:, :2]
    at = np.array([1.0, xu, xv, xu * xu, xu * xv, xv * xv])[: len(cols)]
    return np.asarray(mu + frame @ np.array([xu, xv, float(at @ coef)]))


def _tangent_planes(
    points: np.ndarray, tree: cKDTree, patch: np.ndarray, c_h: np.ndarray, spacing: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, np.ndarray] | None:
    """The flatter half's tangent planes of ``patch``, Cauchy reweighted, or None.

    Returns their points, normals, weights, the noise level (median normal
    spread) and the point where the planes meet in the directions they pin.
    """
    X = points[patch]
    N, planarity, spread = _patch_normals(points, tree, patch, SNAP_NORMAL_NEIGHBORS)
    flat = planarity <= np.median(planarity)
    if np.count_nonzero(flat) < MIN_FIT_POINTS:
        return None
    Xf, Nf = X[flat], N[flat]
    noise = float(np.median(spread[flat]))
    w = np.ones(Xf.shape[0])
    floor = SHARP_FLOOR * spacing
    x = c_h
    for _ in range(5):  # iteratively reweighted: planes that miss the point count less
        ev, V, b = _quadric_directions(Xf, Nf, w, c_h)
        keep = ev >= SNAP_RANK_RATIO * ev[0]
        x = c_h + V[:, keep] @ ((V[:, keep].T @ b) / ev[keep])
        r = np.abs(np.einsum("ij,ij->i", Nf, x - Xf))
        s = max(1.4826 * float(np.median(r)), floor)
        w = 1.0 / (1.0 + (r / (2.0 * s)) ** 2)
    return Xf, Nf, w, noise, np.asarray(x)


def _snap(
    points: np.ndarray,
    tree: cKDTree,
    patch: np.ndarray,
    c_h: np.ndarray,
    spacing: float,
    max_shift: float,
) -> tuple[np.ndarray, int]:
    """Fuse the HKS apex ``c_h`` with the geometry of the patch around it.

    Returns the position and the number of directions the geometry pinned:
    3 or 2 where the patch's tangent planes meet in a point or a line (a sharp
    corner or edge), else 1 (``c_h`` moved onto the local surface).
    """
    surface = _surface_point(points, tree, c_h, SURFACE_NEIGHBORS)
    planes = _tangent_planes(points, tree, patch, c_h, spacing)
    if planes is None:
        return surface, 1
    # take the patch around where the planes meet instead: c_h can be 2-5
    # spacings off a corner (the comment above), and a patch centred there holds
    # one face far more than the others; centred on the corner, the three alike.
    # The basin is not asked again: on a flat field its edge runs anywhere and
    # can cut most of a face off (clean cubes of 2.5k points, seeds 0-9, 11, 13:
    # 69 of 96 corners classified "corner" without the second patch, 95 with it
    # inside the basin, 96 with it whole)
    x_c = planes[4]
    if 0.0 < float(np.linalg.norm(x_c - c_h)) <= max_shift:
        around = np.sort(np.asarray(tree.query_ball_point(x_c, SNAP_RADIUS * spacing)))
        if around.size >= 2 * MIN_FIT_POINTS:
            planes = _tangent_planes(points, tree, around, c_h, spacing) or planes
    Xf, Nf, w, noise, _ = planes
    floor = SHARP_FLOOR * spacing
    ev, V, b = _quadric_directions(Xf, Nf, w, c_h)
    for rank in (3, 2):
        if ev[rank - 1] < SNAP_RANK_RATIO * ev[0]:
            continue
        U = V[:, :rank]
        x_q = c_h + U @ ((U.T @ b) / ev[:rank])
        # sharp only if the planes meet there to within the noise: on a smooth cap
        # (a fillet, an ellipsoid's tip) they do not, and the point they nearly
        # share is off the surface
        residual = float(np.quantile(np.abs(np.einsum("ij,ij->i", Nf, x_q - Xf)), SHARP_QUANTILE))
        if residual > SHARP_RESIDUAL * noise + floor:
            continue
        if float(np.linalg.norm(x_q - c_h)) > max_shift:
            continue
        # a corner: x_q alone (the HKS apex is the worse estimate there, see the
        # comment above); across an edge the mean of the two
        weight = 1.0 if rank == 3 else 0.5
        pos = c_h + weight * (U @ (U.T @ (x_q - c_h)))
        gap = float(np.mean(tree.query(x_q, k=8)[0]))
        if gap <= SNAP_MAX_GAP * spacing + 2.0 * noise:
            return np.asarray(pos), rank
    return surface, 1


def refine_maxima(
    points: np.ndarray,
    values: np.ndarray,
    maxima: np.ndarray,
    *,
    labels: np.ndarray | None = None,
    spacing: float | None = None,
    mass: np.ndarray | None = None,
    snap: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-sample positions of maxima of a smooth function sampled on a cloud.

    See the comment above :data:`FIT_RADIUS` for the method and its measured
    accuracy: the HKS peak fit (an isotropic paraboloid over the basin's top)
    fused with the quadric-error point of the tangent planes around it, which
    is exact at sharp corners and edges and lies on the surface elsewhere.

    Parameters
    ----------
    points : ndarray of shape (n, 3)
    values : ndarray of shape (n,)
        The function, *unsmoothed* (smoothing biases the fit near corners).
    maxima : ndarray of shape (m,), int
        Point indices of the maxima to refine.
    labels : ndarray of shape (n,), int, optional
        Basin of every point (e.g. ``merge_sweep(...)[0]``); each maximum's peak
        fit and first snap patch use only points of its own basin, so two close
        maxima do not pull on each other (the second snap patch, around the
        sharp feature found, is whole).  Default: every point.
    spacing : float, optional
        Sampling size; default ``sqrt(mean(mass))``, or the median distance to
        the 6th nearest neighbour over 2 when no mass is given.
    mass : ndarray of shape (n,), optional
        Point areas (only for the default spacing).
    snap : bool
        Fuse with the geometric snap; ``False`` returns the HKS fit alone.

    Returns
    -------
    positions : ndarray of shape (m, 3)
    rank : ndarray of shape (m,), int64
        How the position was made, an index into :data:`SNAP_KINDS`: ``-1`` the
        sample itself (too few points to fit), 0 the HKS fit alone, 1-3 the
        directions the geometry pinned (surface, edge, corner).
    """
    P = np.asarray(points, dtype=np.float64)
    h = np.asarray(values, dtype=np.float64)
    idx = np.asarray(maxima, dtype=np.int64).ravel()
    if P.ndim != 2 or P.shape[1] != 3 or h.shape != (P.shape[0],):
        raise HKSError("points must have shape (n, 3) and values shape (n,)")
    out = P[idx].copy()
    rank = np.full(idx.shape[0], -1, dtype=np.int64)
    if idx.size == 0:
        return out, rank
    tree = cKDTree(P)
    if spacing is None:
        if mass is not None:
            spacing = math.sqrt(float(np.mean(mass)))
        else:
            spacing = 0.5 * float(np.median(tree.query(P, k=min(7, P.shape[0]))[0][:, -1]))
    if not (spacing > 0 and math.isfinite(spacing)):
        raise HKSError("spacing must be positive", spacing=spacing)
    lab = None if labels is None else np.asarray(labels, dtype=np.int64)
    rho, big = FIT_RADIUS * spacing, SNAP_RADIUS * spacing
    for i, m in enumerate(idx.tolist()):
        x0 = P[m]
        nb = np.asarray(tree.query_ball_point(x0, rho), dtype=np.int64)
        if lab is not None:
            nb = nb[lab[nb] == lab[m]]
        if nb.size < MIN_FIT_POINTS:
            continue
        c = _peak_fit(P[nb], h[nb], x0, rho)
        c_h = x0 if c is None else c
        rank[i] = 0
        out[i] = c_h
        if not snap:
            continue
        nb = np.asarray(tree.query_ball_point(c_h, big), dtype=np.int64)
        if lab is not None:
            nb = nb[lab[nb] == lab[m]]
        if nb.size < 2 * MIN_FIT_POINTS:
            continue
        nb.sort()
        out[i], rank[i] = _snap(P, tree, nb, c_h, spacing, rho)
    return out, rank
