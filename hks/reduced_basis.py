"""A small, smooth basis for the low eigenpairs of large clouds.

Shift-invert Lanczos on the full SPCL needs a Cholesky factor of an n x n
matrix with ~50 non-zeros a row: 9 s and 31 M factor entries at 100k points,
and ~300 solves for 100 eigenpairs.  The low eigenfunctions are smooth, so we
solve instead in the span of a partition-of-unity basis with linear
enrichment (after Nasikun, Brandt & Hildebrandt 2018, "Fast approximation of
Laplace-Beltrami eigenproblems"): m centres chosen by farthest-point sampling,
each with a compactly supported weight ``(1 - (d/rho)^2)^3`` normalised to a
partition of unity, times the functions ``1, u, v`` of the centre's tangent
coordinates.  The Galerkin (Rayleigh-Ritz) projection ``U^T L U``,
``U^T M U`` of the *same* operator is then solved exactly; its eigenvalues are
upper bounds of the operator's, and the lifted eigenvectors ``U y`` are
exactly M-orthonormal.

Farthest-point sampling from the point farthest from the centroid depends only
on distances, so the basis (and the result) does not depend on the pose or on
the order of the points, except at exact distance ties.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .errors import HKSError
from .farthest_points import farthest_point_sample, farthest_point_sample_on_graph
from .neighbors import local_frames, query_workers
from .surface_graph import surface_balls

# support radius in units of the centre spacing: ~7 centres per point.  On the
# sphere at 100k points, 2000 centres (same run): 1.5 gives 0.09 % mean error on the first 24
# eigenvalues in 5.9 s, 2.0 gives 0.11 % in 10.8 s (wider supports couple more
# centres, so the reduced matrix is denser).
DEFAULT_SUPPORT = 1.5


def partition_of_unity_basis(
    points: np.ndarray,
    areas: np.ndarray,
    *,
    n_centres: int,
    support: float = DEFAULT_SUPPORT,
    graph: sparse.csr_matrix | None = None,
    parts: np.ndarray | None = None,
) -> sparse.csr_matrix:
    """Sparse basis ``U`` of shape (n, 3 m) for Rayleigh-Ritz.

    Parameters
    ----------
    points : ndarray of shape (n, 3)
    areas : ndarray of shape (n,)
        Point areas (their sum sets the centre spacing).
    n_centres : int
        m, the number of centres.
    support : float
        Support radius of each centre's weight, in units of the centre spacing
        ``sqrt(area / m)``.
    graph : csr_matrix of shape (n, n), optional
        The operator's surface graph (:mod:`hks.surface_graph`, present where
        thin walls were found): centres and supports are then taken along
        the surface (:func:`_basis_along_surface`).  Without it, in straight
        lines.
    parts : ndarray of shape (n,), optional
        Per point, the separate part of the operator it is on
        (:func:`operator_parts`): without a graph, each part gets its own
        centres and supports (:func:`_basis_per_part`).

    Returns
    -------
    U : scipy.sparse.csr_matrix of shape (n, 3 * m), or wider along the surface
        Along the surface a centre whose support wraps around a rim gets a
        fourth function (:func:`_basis_along_surface`).
    """
    n = points.shape[0]
    m = int(min(n_centres, n))
    if m < 4:
        raise HKSError("the reduced basis needs at least 4 centres")
    if graph is not None:
        return _basis_along_surface(points, areas, m, support, graph)
    if parts is not None:
        return _basis_per_part(points, areas, m, support, parts)
    centres = farthest_point_sample(points, m)
    cpts = points[centres]
    frames = local_frames(cpts, min(12, m - 1))
    rho = support * math.sqrt(float(areas.sum()) / m)
    k = min(m, math.ceil(4.0 * support * support) + 12)
    tree = cKDTree(cpts)
    # grow the support where a point is covered by fewer than 3 centres (thin
    # parts, sparse regions): linear reproduction needs 3
    dist, idx = tree.query(points, k=k, distance_upper_bound=rho, workers=query_workers())
    covered = np.isfinite(dist).sum(axis=1)
    scale = np.ones(n)
    low = covered < 3
    if low.any():
        d3, _ = tree.query(points[low], k=min(3, m), workers=query_workers())
        scale[low] = 1.5 * d3[:, -1] / rho
        dist[low], idx[low] = tree.query(points[low], k=k, workers=query_workers())
    ok = np.isfinite(dist) & (dist < rho * scale[:, None])
    r = np.where(ok, dist, 0.0) / (rho * scale[:, None])
    w = np.where(ok, (1.0 - r * r) ** 3, 0.0)
    psi = w / w.sum(axis=1, keepdims=True)
    ic = np.where(ok, idx, 0)
    diff = points[:, None, :] - cpts[ic]
    u = np.einsum("nkj,nkj->nk", diff, frames.e1[ic]) / rho
    v = np.einsum("nkj,nkj->nk", diff, frames.e2[ic]) / rho
    # row-major masking keeps each point's entries together: the CSR arrays
    # directly (no duplicates to sum, as a COO build would look for), the
    # three functions of a centre side by side; masked before they are
    # interleaved (stacking the (n, k, 3) arrays first took 0.5 s at 100k points)
    live, psi_live = ic[ok], psi[ok]
    cols = np.empty((live.size, 3), dtype=live.dtype)
    vals = np.empty((live.size, 3))
    cols[:, 0], cols[:, 1], cols[:, 2] = 3 * live, 3 * live + 1, 3 * live + 2
    vals[:, 0], vals[:, 1], vals[:, 2] = psi_live, psi_live * u[ok], psi_live * v[ok]
    indptr = np.concatenate([[0], np.cumsum(3 * ok.sum(axis=1))])
    U = sparse.csr_matrix((vals.ravel(), cols.ravel(), indptr), shape=(n, 3 * m))
    U.sort_indices()
    return U


def operator_parts(L: sparse.spmatrix) -> np.ndarray | None:
    """Per point, the connected component of the operator's pattern; None for one.

    Nothing couples two components (two parts in one cloud, or the two shells
    of a closed hollow part), and the operator has a zero eigenvalue for
    each; a basis function whose support spans two of them cannot hold
    either zero mode.  The pattern is symmetric (the operators symmetrise
    their weights, and the kernel's pairs are kept both ways), so its strong
    components are its components: 0.03 s at 50k points, against 0.38 s
    for the undirected search, which builds the transpose.
    """
    count, label = connected_components(L, directed=True, connection="strong")
    return label if count > 1 else None


def _basis_per_part(
    points: np.ndarray, areas: np.ndarray, m: int, support: float, parts: np.ndarray
) -> sparse.csr_matrix:
    """The straight-line basis of each separate part on its own, block by block.

    Farthest points in straight lines put few centres on a part that lies
    close to another (the inner shell of a hollow box whose wall is thinner
    than the centre spacing looks covered by the outer shell's centres), and
    a support that reaches both couples them: the hollow box 3 spacings
    thick at 20k points, 100k points (6.7 spacings; no wall found, so no
    surface graph), 1000 centres 4.5 spacings apart, had one zero
    eigenvalue where the operator has two (exact: 0, 0, 31.2; the reduced
    basis 0, 34.8, 54.8).  So each part gets centres in proportion to its
    area and its own basis.  A part of fewer points than a centre's share
    (as :func:`_basis_along_surface` gives none) goes with the part of its
    nearest point in the others; with one part left, the basis of the
    whole cloud, unchanged.
    """
    n = points.shape[0]
    sizes = np.bincount(parts)
    small = sizes[parts] < max(n // m, 4)
    labels = parts.copy()
    if small.any():
        if small.all():
            return partition_of_unity_basis(points, areas, n_centres=m, support=support)
        big = np.flatnonzero(~small)
        _, near = cKDTree(points[big]).query(points[small], workers=query_workers())
        labels[small] = parts[big[near]]
    kept = np.unique(labels)
    if kept.size == 1:
        return partition_of_unity_basis(points, areas, n_centres=m, support=support)
    total = float(areas.sum())
    rows, cols, vals = [], [], []
    offset = 0
    for part in kept:
        idx = np.flatnonzero(labels == part)
        share = round(m * float(areas[idx].sum()) / total)
        m_part = min(max(share, 4), idx.size)
        block = sparse.coo_matrix(
            partition_of_unity_basis(points[idx], areas[idx], n_centres=m_part, support=support)
        )
        rows.append(idx[block.row])
        cols.append(block.col + offset)
        vals.append(block.data)
        offset += block.shape[1]
    U = sparse.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, offset)
    )
    U.sort_indices()
    return U


# along the surface, candidate supports reach this many support radii, for the
# points that fewer than 3 centres cover within one
SURFACE_REACH = 2.0


def _basis_along_surface(
    points: np.ndarray, areas: np.ndarray, m: int, support: float, graph: sparse.csr_matrix
) -> sparse.csr_matrix:
    """The partition-of-unity basis with centres and supports along the surface graph.

    On a wall thinner than the centre spacing (about 4.5 sample spacings at
    1000 centres and 20k points) a ball in 3-D holds both faces: Euclidean
    farthest points put one centre where the wall needs two, and each weight
    spans both faces, so the basis cannot tell the faces apart and the modes
    that differ between them come out high (tray 3 spacings thick, 20k
    points: 15.4 % mean error on 30 eigenvalues in the basis against 6.5 %
    exact, docs/accuracy.md).  Here the centres are farthest points in graph
    distance, a point belongs to a centre's support when it lies within the
    radius and is surface-connected to it (:func:`hks.surface_graph.surface_balls`:
    the other face is reached only around the rim), the weights keep the
    straight-line distance (smooth), and each centre's tangent frame is the
    PCA of its support's points (the 12 nearest centres of the straight-line
    basis mix the faces at a rim).  A support that wraps around a rim (its
    points spread along the centre's normal by more than ``FOLD_SPREAD``
    sample spacings, RMS) holds both faces at once, where ``u`` and ``v``
    are alike: a mode that differs between the faces is zero at the rim and
    grows away from it with opposite signs, so such a centre also gets
    ``psi h`` with ``h`` the offset along its normal (washer 2 spacings
    thick, 20k points: 5.85 % -> 2.88 % mean error on 30 eigenvalues, the
    exact solve of the same operator 2.31 %; with 3000 centres and no fourth
    function 2.60 %).  On a flat support ``h`` is zero and no column is added.
    """
    n = points.shape[0]
    # no centre on a component smaller than a centre's share of the points:
    # an isolated point as a centre gives zero columns (u = v = 0) and a
    # singular reduced mass matrix (tray 8k points: CHOLMOD and SuperLU fail)
    centres = farthest_point_sample_on_graph(points, graph, m, min_component=max(n // m, 1))
    m = centres.size
    if m < 4:
        raise HKSError("the reduced basis needs at least 4 centres")
    cpts = points[centres]
    rho = support * math.sqrt(float(areas.sum()) / m)
    indptr, pt, dist = surface_balls(graph, points, centres, SURFACE_REACH * rho)
    cc = np.repeat(np.arange(m), np.diff(indptr))
    # a point no centre reaches along the graph (cut off by the sheet tests,
    # or on a component too small for a centre) takes its 3 nearest in a
    # straight line
    lone = np.flatnonzero(np.bincount(pt, minlength=n) == 0)
    if lone.size:
        d3, i3 = cKDTree(cpts).query(points[lone], k=min(3, m), workers=query_workers())
        d3, i3 = d3.reshape(lone.size, -1), i3.reshape(lone.size, -1)
        pt = np.concatenate([pt, np.repeat(lone, d3.shape[1])])
        cc = np.concatenate([cc, i3.ravel()])
        dist = np.concatenate([dist, d3.ravel()])
    order = np.lexsort((cc, dist, pt))  # per point, nearest first (ties by centre)
    pt, cc, dist = pt[order], cc[order], dist[order]
    start = np.searchsorted(pt, np.arange(n))
    count = np.diff(np.append(start, pt.size))
    covered = np.bincount(pt, weights=(dist < rho).astype(np.float64), minlength=n)
    # grow the support where a point is covered by fewer than 3 centres, as in
    # the straight-line basis: linear reproduction needs 3
    scale = np.ones(n)
    low = covered < 3
    third = start + np.minimum(count, 3) - 1  # a point's 3rd nearest centre (or last)
    scale[low] = np.maximum(1.5 * dist[third[low]] / rho, 1.0)
    ok = dist < rho * scale[pt]
    pt, cc, dist = pt[ok], cc[ok], dist[ok]
    r = dist / (rho * scale[pt])
    w = (1.0 - r * r) ** 3
    psi = w / np.bincount(pt, weights=w, minlength=n)[pt]
    # tangent frame of each centre: PCA of its support's points (weighted)
    wc = np.bincount(cc, weights=w, minlength=m)
    moments = [np.bincount(cc, weights=w * points[pt, j], minlength=m) for j in range(3)]
    mean = np.stack(moments, axis=1) / np.maximum(wc, 1e-300)[:, None]
    dev = points[pt] - mean[cc]
    cov = np.einsum("i,ij,ik->ijk", w, dev, dev)
    cov_c = np.zeros((m, 3, 3))
    np.add.at(cov_c, cc, cov)
    _, vecs = np.linalg.eigh(cov_c)
    e1, e2 = vecs[:, :, 2], vecs[:, :, 1]
    diff = points[pt] - cpts[cc]
    u = np.einsum("ij,ij->i", diff, e1[cc]) / rho
    v = np.einsum("ij,ij->i", diff, e2[cc]) / rho
    rows = np.repeat(pt, 3)
    cols = np.stack([3 * cc, 3 * cc + 1, 3 * cc + 2], axis=-1).ravel()
    vals = np.stack([psi, psi * u, psi * v], axis=-1).ravel()
    width = 3 * m
    # a support that wraps around a rim holds both faces of the wall
    # (their offsets along the centre's normal are the wall's thickness
    # apart): there a mode that differs between the faces needs a
    # function of the offset, which u and v (the same on both faces) are not
    h = np.einsum("ij,ij->i", diff, vecs[:, :, 0][cc])
    spread = np.sqrt(np.bincount(cc, weights=w * h * h, minlength=m) / np.maximum(wc, 1e-300))
    folded = spread > FOLD_SPREAD * math.sqrt(float(areas.mean()))
    slot = np.cumsum(folded) - 1
    f = folded[cc]
    rows = np.concatenate([rows, pt[f]])
    cols = np.concatenate([cols, width + slot[cc[f]]])
    vals = np.concatenate([vals, psi[f] * h[f] / rho])
    width += int(folded.sum())
    U = sparse.csr_matrix((vals, (rows, cols)), shape=(n, width))
    U.sort_indices()
    return U


# a centre whose support's points spread this much (RMS, in sample spacings)
# along its normal wraps around a rim or a fold and gets a fourth function
FOLD_SPREAD = 0.25


# The operator finds walls up to its kernel's reach (about 4 sample spacings,
# hks.surface_graph.walls_at_reach) and then hands over its surface graph.  A
# support is wider: 1.5 centre spacings is 6.7 sample spacings at 20k points
# and 1000 centres, 15 at 100k.  A wall between the two is invisible to the
# operator (it needs no graph: no pair of its kernel crosses it) but a ball in
# 3-D holds both faces: plate 4.5 spacings thick at 100k points, 14.3 % mean
# error on 30 eigenvalues in the straight-line basis, 1.3 % along the surface,
# 1.2 % exact (docs/accuracy.md, "Walls thinner than a support").
#: supports narrower than this many sample spacings are not probed: the
#: operator's own wall tests cover walls that thin
STRADDLE_MIN_SPACINGS = 5.0
#: neighbours of the graph the supports then follow (those the operator couples):
#: with 8 the graph's detours left 2 of 200 probes of the sphere (20k points)
#: missing 15-18 % of their balls, with 12 at most 0.7 %
BASIS_GRAPH_NEIGHBORS = 12
#: the first farthest-point centres whose straight-line supports are probed
STRADDLE_PROBES = 200
#: a probe straddles when this fraction of the points in its ball is not
#: surface-connected to it
STRADDLE_MISSED = 0.1
#: the basis follows the surface when this fraction of the probes straddles
STRADDLE_FRACTION = 0.02


def operator_basis(
    points: np.ndarray,
    areas: np.ndarray,
    L: sparse.spmatrix,
    sheet_graph: sparse.csr_matrix | None,
    *,
    n_centres: int,
    support: float,
) -> sparse.csr_matrix:
    """The reduced basis of an operator: :func:`partition_of_unity_basis` with the
    operator's surface graph when it has one; else along the graph of its
    couplings (:func:`coupling_graph`) when straight-line supports would
    straddle two sheets (:func:`straddling_fraction`), else in straight lines,
    part by part (:func:`operator_parts`).  What :func:`hks.laplacian_spectrum`
    and the pipeline solve in."""
    if sheet_graph is not None:
        return partition_of_unity_basis(
            points, areas, n_centres=n_centres, support=support, graph=sheet_graph
        )
    n = points.shape[0]
    m = int(min(n_centres, n))
    rho = support * math.sqrt(float(areas.sum()) / max(m, 1))
    if m >= 4 and rho > STRADDLE_MIN_SPACINGS * math.sqrt(float(areas.mean())):
        tree = cKDTree(points)  # one tree for the graph and the probes' balls
        graph = coupling_graph(points, L, tree=tree)
        if straddling_fraction(points, graph, rho, tree=tree) > STRADDLE_FRACTION:
            return partition_of_unity_basis(
                points, areas, n_centres=m, support=support, graph=graph
            )
    return partition_of_unity_basis(
        points, areas, n_centres=m, support=support, parts=operator_parts(L)
    )


def coupling_graph(
    points: np.ndarray,
    L: sparse.spmatrix,
    k: int = BASIS_GRAPH_NEIGHBORS,
    *,
    tree: cKDTree | None = None,
) -> sparse.csr_matrix:
    """Symmetric graph (edge lengths) of each point's ``k`` nearest that ``L`` couples.

    Where the operator found no wall, its kernel pairs are the surface's (a
    pair across a wall would have shown as one), so its nearest coupled
    neighbours join a point to its own sheet; a nearest neighbour the
    operator does not couple (an isolated point's, across a gap) is left out.
    """
    n = points.shape[0]
    k = min(k, n - 1)
    tree = cKDTree(points) if tree is None else tree
    dist, nb = tree.query(points, k=k + 1, workers=query_workers())
    K = sparse.csr_matrix(
        (dist[:, 1:].ravel(), nb[:, 1:].ravel(), np.arange(0, n * k + 1, k)), shape=(n, n)
    )
    K = K.multiply(sparse.csr_matrix(L) != 0).tocsr()
    K = K.maximum(K.T).tocsr()
    K.eliminate_zeros()
    K.sort_indices()
    return K


def straddling_fraction(
    points: np.ndarray, graph: sparse.csr_matrix, rho: float, *, tree: cKDTree | None = None
) -> float:
    """Fraction of probe supports (radius ``rho``) that hold another sheet.

    The first :data:`STRADDLE_PROBES` farthest points (the first centres the
    basis would take) each count the points of their ball in 3-D and those
    of it the surface reaches (:func:`hks.surface_graph.surface_balls`); a
    probe straddles when more than :data:`STRADDLE_MISSED` of its ball is
    not reached.  On a smooth sheet (the sphere) and across creases every
    point is; on the faces of a wall thinner than ``rho`` the other face is
    not (plate 4.5 spacings thick, 100k points: 72 % of the probes).
    """
    probes = farthest_point_sample(points, min(STRADDLE_PROBES, points.shape[0]))
    indptr, _, _ = surface_balls(graph, points, probes, rho)
    tree = cKDTree(points) if tree is None else tree
    ball = tree.query_ball_point(points[probes], rho, return_length=True, workers=query_workers())
    missed = 1.0 - np.diff(indptr) / np.maximum(ball, 1)
    return float(np.mean(missed > STRADDLE_MISSED))


# When the eigensolve uses the reduced basis, and with how many centres.
# Sphere, 100 eigenpairs, same run: at 100k points 1000 centres gave 0.034 % mean /
# 0.081 % max error on the first 24 eigenvalues with a 3.5 s solve, 2000 centres
# 0.092 % / 0.184 % in 16 s, and shift-invert on the full SPCL 0.11 % in ~40 s; at
# 1M points 1000 centres give 0.07 % / 0.14 %.
CENTRES_PER_EIGENPAIR = 10
REDUCED_MIN_POINTS_PER_CENTRE = 8
# Smaller clouds get fewer centres, one per POINTS_PER_SMALL_CENTRE points (the
# density the large-cloud rule allows too), down to MIN_CENTRES_PER_EIGENPAIR: for
# many eigenpairs of a few thousand points the exact shift-invert is dominated by
# ARPACK's n k^2 work.  One centre per 12 points (416 at 5k, 100 eigenpairs) was
# measured 0.14 % from the exact solve in ~0.6x its time, but it lost a corner
# correspondence of a 3,500-point cube at 60 eigenpairs
# (tests/core/test_matching.py); one per 8 points (625 at 5k) is 0.08 % from the
# exact solve with supports of 1.5 (0.10 % with SMALL_CLOUD_SUPPORT) and keeps
# it, at about the exact solve's time (0.63 s vs 0.66 s, loaded machine).
POINTS_PER_SMALL_CENTRE = 8
MIN_CENTRES_PER_EIGENPAIR = 6
# below this many eigenpairs the exact solve of a small cloud is cheap anyway
SMALL_CLOUD_MIN_EIGENPAIRS = 50
# Support of a basis with fewer than CENTRES_PER_EIGENPAIR centres per eigenpair
# (the small-cloud rule).  There the reduced solve is most of the cost of a
# whole analysis (100 eigenpairs of 5k points: 1875 unknowns, ~221 shift-invert
# solves with a factor that is 40 % dense), and the factor's fill grows with
# the couplings, i.e. with the support.  Sphere, 5k points, 100 eigenpairs, 625
# centres, same run, one thread (loaded machine): support 1.5 is 0.081 % mean /
# 0.100 % max from the exact solve, 1.4 0.100 % / 0.131 % in 7-16 % less CPU
# time for the whole build + solve + HKS, 1.3 0.133 % / 0.177 % in 18-22 % less;
# against l(l+1) all three are 1.19-1.22 % mean (the operator's own error).  1.4
# keeps the margins of tests/core/test_matching.py's partial-view matches (3,000
# points, 60 eigenpairs: 8.38 and 11.01, as with 1.5); 1.3 cut one to 5.81.
SMALL_CLOUD_SUPPORT = 1.4


def reduced_basis_support(n_centres: int, n_eigenpairs: int) -> float:
    """Support (in centre spacings) of the basis of ``n_centres`` centres for ``n_eigenpairs``."""
    if n_centres < CENTRES_PER_EIGENPAIR * n_eigenpairs:
        return SMALL_CLOUD_SUPPORT
    return DEFAULT_SUPPORT


# On a cloud with a wall (the operator found one: ``sheet_graph`` is set) the
# basis gets at least one centre per WALLED_POINTS_PER_CENTRE points, up to
# WALLED_MAX_CENTRES_PER_EIGENPAIR per eigenpair.  A wall's thickness is counted
# in sample spacings, while the centre spacing in sample spacings grows as
# sqrt(points per centre): 4.5 at 20k points and 1000 centres, 10 at 100k.  The
# wider the supports against the wall, the more of the modes that differ
# between its two faces the basis misses at a rim.  Walls 2 spacings thick,
# 100k points (issue #12, the bench's points, mean error on 30 eigenvalues,
# reduced solve's seconds on a loaded machine; docs/accuracy.md, "Walls of 2
# spacings at 100k points: more centres"):
#
#   centres   washer            plate
#   1000      2.45 %  (26 s)    2.87 %  (18 s)
#   2000      1.95 %  (44 s)    2.20 %  (17 s)
#   3000      1.75 %  (37 s)    1.96 %  (40 s)
#   4000      1.68 %  (38 s)    1.88 %  (41 s)
#   exact     1.47 %  (61 s)    1.71 %  (48 s)
#
# Below 33k points the rule gives fewer centres than CENTRES_PER_EIGENPAIR per
# eigenpair: the 20k counts (and results) are unchanged.  The cap keeps the
# reduced problem of a walled million-point cloud at the size measured here.
WALLED_POINTS_PER_CENTRE = 33
WALLED_MAX_CENTRES_PER_EIGENPAIR = 40


def reduced_basis_centres(
    n_points: int, n_eigenpairs: int, n_centres: int | None = None, *, walled: bool = False
) -> int | None:
    """Centres of the reduced basis the eigensolve uses, or None for the exact solve.

    With ``n_centres`` given: that many, if there are at least
    ``REDUCED_MIN_POINTS_PER_CENTRE`` points per centre.  Otherwise
    ``CENTRES_PER_EIGENPAIR`` per eigenpair for large clouds (on a ``walled``
    cloud at least one per ``WALLED_POINTS_PER_CENTRE`` points, at most
    ``WALLED_MAX_CENTRES_PER_EIGENPAIR`` per eigenpair), fewer (one per
    ``POINTS_PER_SMALL_CENTRE`` points, at least ``MIN_CENTRES_PER_EIGENPAIR``
    per eigenpair) for clouds of a few thousand points and many eigenpairs.
    """
    if n_centres is not None:
        return n_centres if n_points >= REDUCED_MIN_POINTS_PER_CENTRE * n_centres else None
    full = CENTRES_PER_EIGENPAIR * n_eigenpairs
    if n_points >= REDUCED_MIN_POINTS_PER_CENTRE * full:
        if walled:
            walled_m = min(
                n_points // WALLED_POINTS_PER_CENTRE,
                WALLED_MAX_CENTRES_PER_EIGENPAIR * n_eigenpairs,
            )
            return max(full, walled_m)
        return full
    small = n_points // POINTS_PER_SMALL_CENTRE
    if (
        n_eigenpairs >= SMALL_CLOUD_MIN_EIGENPAIRS
        and small >= MIN_CENTRES_PER_EIGENPAIR * n_eigenpairs
    ):
        return small
    return None
