"""Laplace–Beltrami operators estimated directly from points.

Conventions: ``L`` is positive semi-definite (the *negative* Laplace–Beltrami,
as in the seed paper's eq. (2): off-diagonals <= 0, diagonal >= 0), ``M`` is a
diagonal mass matrix, and eigenpairs solve ``L phi = lambda M phi``.

Methods
-------
``"pcl"``
    Belkin, Sun & Wang (2009): row p is
    ``(Lf)(p) = 1/(4 pi t^2) sum_q A_q^(p) exp(-|p-q|^2/4t) (f(p)-f(q))``
    with ``A_q^(p)`` one third of q's star area in *p's own* local Delaunay of
    the neighbours projected onto p's PCA tangent plane.  Asymmetric.
    Returned as ``L`` with ``M = I`` (the operator is already "per unit area").
``"spcl"`` (default)
    The weak (Galerkin) form of the same kernel: stiffness
    ``W_pq = A_p A_q G_t(p, q)``, diagonal reset to minus the row sum, mass
    ``M = diag(A)``.  Symmetric, rows sum to zero, off-diagonals <= 0, PSD
    (it is a weighted graph Laplacian), and ``M^-1 L`` is exactly the PCL with
    consistent areas.  Averaging the PCL across the diagonal without
    re-deriving the diagonal breaks the zero row sums (docs/architecture.md, "SPCL: the weak form").
``"spcl_average"``
    The literal cross-diagonal average ``(P + P^T) / 2`` of the PCL with the
    diagonal kept from P, for comparison only.  Not a true Laplacian.
``"robust"``
    robust-laplacian's point-cloud Laplacian (Sharp & Crane 2020), the
    reference to compare against.  Needs the optional ``robust`` extra.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numba import njit, prange
from scipy import sparse
from scipy.spatial import cKDTree

from . import _local_delaunay, creases, surface_graph
from .errors import DegenerateGeometryError, HKSError, TooFewPointsError
from .neighbors import LocalFrames, build_tree, local_frames, query_workers, radius_graph
from .sampling_criterion import WallReport

Method = Literal["pcl", "spcl", "spcl_average", "robust"]
TimeRule = Literal["factor", "absolute", "theory"]
Normalization = Literal["moment", "analytic"]
METHODS: tuple[str, ...] = ("pcl", "spcl", "spcl_average", "robust")

# Defaults chosen by measurement on the sphere (see README, "Accuracy").
DEFAULT_AREA_NEIGHBORS = 24
DEFAULT_T_FACTOR = 2.0
# Gaussian truncation in units of sigma = sqrt(2 t).  With the flat-space
# normalisation the kernel must reach ~4 sigma or every eigenvalue is biased low
# (docs/architecture.md, "Kernel truncation and moment normalisation"); the moment
# normalisation is computed from the truncated kernel itself, so 2 sigma suffices
# (sphere, 20k points, t = 2 eps^2: 0.54 % mean error at 2 sigma / 50 neighbours a
# row, 0.43 % at 2.5 sigma / 79 a row).
DEFAULT_KERNEL_RADIUS = {"moment": 2.0, "analytic": 4.0}
MIN_POINTS = 30


@dataclass(frozen=True)
class LaplacianOperator:
    """A point-cloud Laplacian with everything measured while building it.

    Attributes
    ----------
    L : scipy.sparse.csr_matrix of shape (n, n)
    M : scipy.sparse.dia_matrix of shape (n, n)
        Diagonal mass (point areas); identity for ``"pcl"``/``"spcl_average"``.
    areas : ndarray of shape (n,)
        Per-point area A_p (its share of its local Delaunay star).
    spacing : float
        Sampling size epsilon = sqrt(mean area): the side of the average
        point's cell, independent of how regular the sampling is.
    t : float
        Heat time of the Gaussian kernel.
    method : str
    n_boundary : int
        Points whose local star is open (on a scan boundary or a thin part).
    mean_degree : float
        Average neighbours per row.
    wall_thickness : float
        Thinnest wall found (:func:`hks.surface_graph.wall_thickness`: by the
        kNN or at the kernel's reach; inf when none is within the kernel).
    thin_wall_fraction : float
        Fraction of points that see the opposite face of a wall.
    points : ndarray of shape (n, 3), optional
        The points the operator was built on: :func:`hks.laplacian_spectrum`
        builds its reduced basis on them (the fast path for large clouds).
    sheet_graph : csr_matrix of shape (n, n), optional
        The surface graph of :mod:`hks.surface_graph` when a wall was found
        (None otherwise): the reduced basis then takes its centres and
        supports along it, so that its functions do not span both faces.

    An operator unpacks as ``L, M = op`` (the older tuple form of
    :func:`point_cloud_laplacian`).
    """

    L: sparse.csr_matrix
    M: sparse.dia_matrix
    areas: np.ndarray
    spacing: float
    t: float
    method: str
    n_boundary: int
    mean_degree: float
    warnings: list[str] = field(default_factory=list)
    wall_thickness: float = math.inf
    thin_wall_fraction: float = 0.0
    points: np.ndarray | None = None
    sheet_graph: sparse.csr_matrix | None = None

    @property
    def total_area(self) -> float:
        return float(self.areas.sum())

    def __iter__(self) -> Iterator[sparse.spmatrix]:
        return iter((self.L, self.M))


def resolve_time(spacing: float, *, t: float | None, t_factor: float, t_rule: TimeRule) -> float:
    """Heat time of the kernel from the rule.

    ``"factor"``: ``t = t_factor * eps^2`` (practical default).  ``"theory"``: the
    seed's ``t = eps^(2/5)``, the rate of the convergence proof; huge for fine
    samplings, so only meaningful in normalised units.  ``"absolute"``: ``t``.
    """
    if t_rule == "absolute":
        if t is None or not t > 0:
            raise HKSError("t_rule='absolute' needs a positive t", t=t)
        return float(t)
    if t_rule == "theory":
        return float(spacing**0.4)
    if t_rule == "factor":
        if not t_factor > 0:
            raise HKSError("t_factor must be positive", t_factor=t_factor)
        return float(t_factor * spacing**2)
    raise HKSError(f"unknown t_rule {t_rule!r}; use factor, absolute or theory", t_rule=t_rule)


def estimate_operator(
    points: np.ndarray,
    *,
    method: Method = "spcl",
    n_neighbors: int = DEFAULT_AREA_NEIGHBORS,
    t: float | None = None,
    t_factor: float = DEFAULT_T_FACTOR,
    t_rule: TimeRule | None = None,
    kernel_radius: float | None = None,
    normalization: Normalization | None = None,
) -> LaplacianOperator:
    """Build the point-cloud Laplacian of ``points``.

    Parameters
    ----------
    points : ndarray of shape (n, 3)
        Cleaned, centred points (see :func:`hks.clean_points`).
    method : {"spcl", "pcl", "spcl_average", "robust"}
    n_neighbors : int
        Neighbours of the local Delaunay that gives each point's area and PCA
        frame.  About 20-24 recover the area; 12 misses some of the star.
    t : float, optional
        Absolute heat time.  Giving it implies ``t_rule="absolute"``.
    t_factor : float
        ``t = t_factor * eps^2`` when ``t_rule="factor"`` (the default rule).
    t_rule : {"factor", "absolute", "theory"}, optional
    kernel_radius : float, optional
        Gaussian truncation radius in units of sigma = sqrt(2 t); default 2 with
        the moment normalisation, 4 with the analytic one.
    normalization : {"moment", "analytic"}, optional
        The factor S(eps) of the seed's eq. (2).  ``"analytic"`` is the
        flat-space 1/(4 pi t^2).  ``"moment"`` (default for ``"spcl"``) scales each
        point's kernel so that its discrete second tangential moment equals the
        continuum one: then the operator is exact on quadratics at every point,
        which removes the low bias that a kernel only a few spacings wide shows
        with random sampling (measured on the sphere, N=20k, t=eps^2: -3.3 % mean
        eigenvalue error with the analytic factor).

    Returns
    -------
    LaplacianOperator
    """
    pts = _as_points(points)
    if method not in METHODS:
        raise HKSError(
            f"unknown method {method!r}; choose one of {', '.join(METHODS)}", method=method
        )
    if n_neighbors < 6:
        raise HKSError("n_neighbors must be at least 6", n_neighbors=n_neighbors)
    rule: TimeRule = t_rule or ("absolute" if t is not None else "factor")
    n = pts.shape[0]
    if n < max(MIN_POINTS, n_neighbors + 1):
        raise TooFewPointsError(
            f"the cloud has {n} points; at least {max(MIN_POINTS, n_neighbors + 1)} are needed",
            n_points=n,
            required=max(MIN_POINTS, n_neighbors + 1),
        )
    tree = build_tree(pts)
    # neighbourhoods restricted to the point's own sheet (hks.surface_graph):
    # on a wall thinner than the neighbourhood the other face stays out of the
    # tangent plane, the area star and the kernel; away from walls nothing changes
    knn = local_frames(pts, n_neighbors, tree)
    sheets = surface_graph.same_sheet(pts, knn)
    # near a crease that stands clear of the noise (hks.creases) the frames
    # are the 8-neighbour ones of the point's own face, the stars are those
    # of the surface unfolded across the edge, and the kernel and its moment
    # take distances over the fold; on a cloud without a crease nothing is
    # found and nothing changes
    crease = creases.find_creases(pts, knn)
    creased = crease.rows & ~sheets.walled
    if creased.any():
        sheets = dataclasses.replace(sheets, frames=crease.frames_on(sheets.frames, creased))
    # the stars are unfolded on every crease row, walled or not: next to the
    # rim of a plate 3 spacings thick a lifted 3-D star spans the rim face
    # (the points 1-2 spacings from the rim: 1.10 of their true area; the
    # plate 1.014, with unfolded stars 1.001)
    areas, boundary = _vertex_areas(pts, sheets.frames, tree, sheets, sheets.walled, crease.rows)
    if not np.all(np.isfinite(areas)) or areas.sum() <= 0:
        raise DegenerateGeometryError("the points span no area: they are collinear or identical")
    spacing = float(math.sqrt(areas.mean()))
    # a wall under 2 spacings has both faces among the 8 nearest: the
    # detection sees few of its points (washer 0.9 spacings: 6 %), so the
    # sheet tests run on every point (area 0.56 -> 0.85 of the true one).  The
    # pairs across are counted on every point here, also where no wall was
    # found: the crease pairs that fakes on abc4.stl (no wall) send it to the
    # tests on every point too, 7.4 -> 2.6 % mean error (docs/accuracy.md);
    # the report below counts only the walls found
    wall, wall_frac = (
        surface_graph.wall_thickness(pts, sheets, among_seen=False)
        if sheets.any
        else (math.inf, 0.0)
    )
    if not WallReport(wall, spacing, wall_frac, n).resolved and not sheets.walled.all():
        sheets = surface_graph.same_sheet(pts, knn, everywhere=True)
        creased = np.zeros(n, dtype=np.bool_)  # every row is a wall row now
        areas, boundary = _vertex_areas(
            pts, sheets.frames, tree, sheets, sheets.walled, crease.rows
        )
        spacing = float(math.sqrt(areas.mean()))
    wall, wall_frac = surface_graph.wall_thickness(pts, sheets) if sheets.any else (math.inf, 0.0)
    frames = sheets.frames
    # triangles and the moment in 3-D only near walls and creases: on noisy
    # scans a 3-D star inflates the area (docs/accuracy.md)
    lift = sheets.walled | creased
    if method == "robust":
        return _robust(pts, n_neighbors, areas, spacing, int(boundary.sum()))
    tt = resolve_time(spacing, t=t, t_factor=t_factor, t_rule=rule)
    norm = normalization or ("moment" if method == "spcl" else "analytic")
    if norm not in ("moment", "analytic"):
        raise HKSError(f"unknown normalization {norm!r}; use moment or analytic")
    reach = DEFAULT_KERNEL_RADIUS[norm] if kernel_radius is None else float(kernel_radius)
    if not reach > 0:
        raise HKSError("kernel_radius must be positive", kernel_radius=kernel_radius)
    radius = reach * math.sqrt(2.0 * tt)
    k_guess = math.ceil(1.3 * math.pi * radius**2 / max(np.median(areas), 1e-300)) + 8
    if k_guess > 5000:
        raise HKSError(
            f"the heat time t={tt:.3g} is too large for the sampling (eps={spacing:.3g}): "
            f"about {k_guess} neighbours per point would be needed",
            t=tt,
            spacing=spacing,
        )
    d2 = radius_graph(pts, radius, tree=tree, k_guess=k_guess)
    # a wall thicker than the kNN patch but inside the kernel's reach (3.5-4
    # spacings) is seen on the kernel's own pairs; it only restricts the kernel
    reached = surface_graph.walls_at_reach(pts, sheets, d2)
    if reached is not sheets:  # the report covers every wall the kernel is kept off
        sheets = reached
        wall, wall_frac = surface_graph.wall_thickness(pts, sheets)
    warnings: list[str] = []
    wall_warning = WallReport(wall, spacing, wall_frac, n).warning
    if wall_warning:
        warnings.append(wall_warning)
    d2 = surface_graph.restrict_to_sheet(d2, sheets, pts)
    if creased.any():
        d2 = creases.unfolded_distances(pts, d2, frames.normals, crease.rows)
    gauss = np.exp(-d2.data / (4.0 * tt)) / (4.0 * math.pi * tt * tt)
    rows = np.repeat(np.arange(n), np.diff(d2.indptr))
    mean_degree = float(d2.nnz / n)
    if method == "spcl":
        w = areas[rows] * areas[d2.indices] * gauss
        if norm == "moment":
            w *= _moment_scale(pts, frames.normals, d2, w / areas[rows], lift)
        W = sparse.csr_matrix((w, d2.indices, d2.indptr), shape=(n, n))
        # the pattern is symmetric and so are the weights, up to rounding of the
        # product order; symmetrise exactly so that L == L.T bit for bit
        W = (W + W.T) * 0.5
        L = _laplacian_from_weights(W)
        M = sparse.diags(areas)
    else:
        # PCL: areas of neighbours in p's own local triangulation
        a_local = _local_delaunay.patch_areas(
            pts, d2.indptr, d2.indices.astype(np.int64), frames.e1, frames.e2
        )
        P = sparse.csr_matrix((a_local * gauss, d2.indices, d2.indptr), shape=(n, n))
        if method == "pcl":
            L = _laplacian_from_weights(P)
        else:  # spcl_average: literal average, diagonal of the PCL kept
            diag = np.asarray(P.sum(axis=1)).ravel()
            off = (P + P.T) * 0.5
            L = (sparse.diags(diag) - off).tocsr()
        M = sparse.diags(np.ones(n))
    if boundary.any():
        warnings.append(f"{int(boundary.sum())} points lie on an open boundary of their patch")
    return LaplacianOperator(
        L=L.tocsr(),
        M=M.todia(),
        areas=areas,
        spacing=spacing,
        t=tt,
        method=method,
        n_boundary=int(boundary.sum()),
        mean_degree=mean_degree,
        warnings=warnings,
        wall_thickness=wall,
        thin_wall_fraction=wall_frac,
        points=pts,
        sheet_graph=sheets.graph,
    )


def point_cloud_laplacian(
    points: np.ndarray, *, method: Method = "spcl", **kwargs: object
) -> LaplacianOperator:
    """The Laplacian of ``points``; see :func:`estimate_operator` for the parameters.

    Pass the result to :func:`hks.laplacian_spectrum` whole: it carries the
    points and areas that the fast (reduced-basis) eigensolve needs.  It still
    unpacks as ``L, M = point_cloud_laplacian(points)``, but ``(L, M)`` alone
    can only be solved exactly, which is slower for large clouds.
    """
    return estimate_operator(points, method=method, **kwargs)  # type: ignore[arg-type]


def _moment_scale(
    pts: np.ndarray,
    normals: np.ndarray,
    d2: sparse.csr_matrix,
    kernel_mass: np.ndarray,
    lift: np.ndarray,
) -> np.ndarray:
    """Per-edge factor (s_p + s_q)/2 with s_p = 4 / sum_q A_q G_pq |P_p(q - p)|^2.

    In the plane, the integral of G_t(r) r^2 is 4 exactly; P_p projects onto
    p's tangent plane.  ``kernel_mass`` holds A_q G_pq for every stored edge.
    On the rows of ``lift`` (near a wall or a crease) the moment is taken of
    the distance the Gaussian uses instead (3-D, or unfolded over a crease,
    :func:`hks.creases.unfolded_distances`): the tangential projection
    shrinks the distances to the other face and inflates s_p there.
    Elsewhere the tangential one is kept: on a smooth sheet the two differ by
    O(r^4 kappa^2) and the tangential is the more accurate (sphere, 20k
    points: 0.39 % against 0.53 % mean error).  At creases alone the 3-D
    moment broke the cube's corner tests; with the face frames, unfolded
    stars and unfolded distances they hold (docs/accuracy.md).
    """
    m2 = _second_moments(
        pts, normals, d2.indptr, d2.indices, d2.data, kernel_mass, np.ascontiguousarray(lift)
    )
    s = 4.0 / np.where(m2 > 0, m2, np.inf)
    s[~np.isfinite(s) | (s == 0)] = 1.0  # isolated points keep the analytic factor
    return _edge_means(s, d2.indptr, d2.indices)


# _moment_scale's loops, compiled: the NumPy form (gathers of (nnz, 3) point
# differences, an einsum, a bincount) took 1.4 s at 100k points, ~5 M pairs.
# Each row's sum runs over its pairs in stored order, as np.bincount adds them,
# and the normal offset adds its three products as the einsum did here,
# (x + z) + y (NumPy 2.4's einsum on this machine; a fixed order now), so
# the bits are the same (tests/core/test_laplacian.py)


@njit(cache=True, parallel=True)
def _second_moments(
    pts: np.ndarray,
    normals: np.ndarray,
    indptr: np.ndarray,
    indices: np.ndarray,
    d2: np.ndarray,
    kernel_mass: np.ndarray,
    lift: np.ndarray,
) -> np.ndarray:
    """Per row, sum of ``kernel_mass * |P_p(q - p)|^2`` (3-D squared distance on ``lift``)."""
    n = indptr.size - 1
    m2 = np.zeros(n)
    for i in prange(n):
        acc = 0.0
        for e in range(indptr[i], indptr[i + 1]):
            if lift[i]:
                t2 = d2[e]
            else:
                j = indices[e]
                # the terms grouped as NumPy's einsum adds them (x + z) + y
                nrm = (pts[j, 0] - pts[i, 0]) * normals[i, 0]
                nrm += (pts[j, 2] - pts[i, 2]) * normals[i, 2]
                nrm += (pts[j, 1] - pts[i, 1]) * normals[i, 1]
                t2 = d2[e] - nrm * nrm
            acc += kernel_mass[e] * t2
        m2[i] = acc
    return m2


@njit(cache=True, parallel=True)
def _edge_means(s: np.ndarray, indptr: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """``(s_p + s_q) / 2`` for every stored pair (p, q)."""
    out = np.empty(indices.size)
    for i in prange(indptr.size - 1):
        for e in range(indptr[i], indptr[i + 1]):
            out[e] = 0.5 * (s[i] + s[indices[e]])
    return out


def _vertex_areas(
    pts: np.ndarray,
    frames: LocalFrames,
    tree: cKDTree,
    sheets: surface_graph.Sheets,
    lift: np.ndarray,
    unfold: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Star area / 3 of every point in its local Delaunay, grown until certain.

    With random sampling about 1 % of the Delaunay stars reach beyond the 24
    nearest neighbours (long thin triangles) and an incomplete star loses area
    (measured: -0.9 % total area on the sphere at k=24).  A star is certain once
    all its circumcircles lie inside the patch; the uncertain ones are redone with
    a patch four times as large (same PCA frame), then eight times (sphere of
    20k points: 7.6 % of the stars); a grown patch leaves out the other face
    of a wall it reaches (a wall thicker than the kNN patch, which the sheet
    tests did not see).  Near a wall only surface-connected neighbours (``sheets.valid``,
    :mod:`hks.surface_graph`) enter a star; on the rows of ``lift`` its
    triangles are measured in 3-D.  On the rows of ``unfold`` (near a crease,
    :mod:`hks.creases`) the neighbours on the other face are first unfolded
    into the point's plane (:func:`hks._local_delaunay.unfolded_star_areas`).
    """
    n, k = frames.neighbors.shape
    k0 = k
    centers = np.arange(n)
    areas, boundary, certain = _stars(
        pts, frames, centers, frames.neighbors, sheets.valid, lift, unfold
    )
    clearance = surface_graph._noise_clearance(
        pts, frames, surface_graph.gap_threshold(frames.distances)
    )
    for grow in (4, 8):
        redo = np.flatnonzero(~certain)
        kk = min(grow * k, n - 1)
        if redo.size == 0 or kk <= k:
            break
        dist, idx = tree.query(pts[redo], k=kk + 1, workers=query_workers())
        idx = np.ascontiguousarray(idx[:, 1:].astype(np.int64))
        # the grown patch (96 / 192 neighbours, 5.5 / 8 spacings across)
        # reaches the other face of a wall too thick for the kNN patch, which
        # the sheet tests did not see (sheet bracket, 3.6 spacings): projected
        # into the plane its points cut the star (far from any edge: 0.92 of
        # the true area).  That layer is dropped: beyond a gap, clear of the
        # noise and a sheet of points, not a noise tail (bracket: 18 or more
        # in 95 % of its rows; noisy sphere and cube: at most 6 and 10; with
        # no clearance and no count the noisy sphere went 1.001 -> 1.012), or
        # point by point where it lies steeply under the centre (a wall of
        # 4.5-5 spacings: only a cap of the other face in the patch)
        ok = ~_across_in_grown_patch(pts, frames, redo, idx, dist[:, 1:], clearance, k0)
        near = np.flatnonzero(sheets.walled[redo])
        if near.size and sheets.graph is not None:
            ok[near] &= surface_graph.connected_mask(
                sheets.graph,
                np.arange(0, near.size * kk + 1, kk),
                idx[near].ravel(),
                dist[near, 1:].ravel(),
                sources=redo[near],
            ).reshape(near.size, kk)
        a2, b2, c2 = _stars(pts, frames, redo, idx, ok, lift, unfold)
        areas[redo], boundary[redo] = a2, b2
        certain[redo] = c2
        k = kk
    # a point whose own-sheet neighbours do not surround it at all (isolated by
    # the sheet tests: noise, a spike) keeps the star of all its neighbours
    empty = np.flatnonzero(~(areas > 0) & sheets.walled)
    if empty.size:
        a3, b3, _ = _local_delaunay.star_areas(
            pts,
            empty,
            np.ascontiguousarray(frames.neighbors[empty]),
            np.ones((empty.size, k0), dtype=np.bool_),
            frames.e1[empty],
            frames.e2[empty],
            frames.normals[empty],
            lift[empty],
        )
        areas[empty], boundary[empty] = a3, b3
    return areas, boundary


def _across_in_grown_patch(
    pts: np.ndarray,
    frames: LocalFrames,
    centers: np.ndarray,
    idx: np.ndarray,
    dist: np.ndarray,
    clearance: np.ndarray,
    k0: int,
) -> np.ndarray:
    """Which points of a grown patch lie on the other face of a wall, shape of ``idx``.

    Beyond a gap along the normal (:func:`hks.surface_graph.other_sheet`) and
    clear of the centre's noise, a layer goes when it is a sheet of points
    (half a kNN patch or more; a noise tail beyond a gap has a few) or, point
    by point, when it lies steeper than 45 degrees below or above the centre
    (offset > tangential distance).  The steep points are those that project
    into the star itself; a wall of 5 spacings has only a cap of its other
    face inside the 96-neighbour patch, often under half a kNN patch, and
    those points sat right under the centre: a pipe 5 spacings thick lost
    6 % of its area there, stars at 0.37 of their area on 5 % of the rows.
    On a smooth sheet the own face lies s^2 / 2R off the plane, steep only
    beyond s = 2R.
    """
    offset = np.abs(np.einsum("nkj,nj->nk", pts[idx] - pts[centers, None], frames.normals[centers]))
    across = surface_graph.other_sheet(
        pts, frames, centers=centers, neighbors=idx, distances=dist
    ) & (offset > clearance[centers, None])
    sheet_of_points = (across.sum(axis=1) >= k0 // 2)[:, None]
    steep = 2.0 * offset * offset > dist * dist
    return across & (sheet_of_points | steep)


def _stars(
    pts: np.ndarray,
    frames: LocalFrames,
    centers: np.ndarray,
    neighbors: np.ndarray,
    valid: np.ndarray,
    lift: np.ndarray,
    unfold: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The stars of ``centers``: planar or lifted, unfolded on the rows of ``unfold``."""
    e1, e2, nn = frames.e1[centers], frames.e2[centers], frames.normals[centers]
    areas, boundary, certain = _local_delaunay.star_areas(
        pts, centers, neighbors, valid, e1, e2, nn, lift[centers]
    )
    rows = np.flatnonzero(unfold[centers]) if unfold is not None else np.zeros(0, np.int64)
    if rows.size:
        a, b, c = _local_delaunay.unfolded_star_areas(
            pts,
            centers[rows],
            np.ascontiguousarray(neighbors[rows]),
            np.ascontiguousarray(valid[rows]),
            e1[rows],
            e2[rows],
            nn[rows],
            frames.normals,
            frames.planarity,
            creases.FLAT_PLANARITY,
            math.cos(creases.CREASE_ANGLE),
        )
        areas[rows], boundary[rows], certain[rows] = a, b, c
    return areas, boundary, certain


def _laplacian_from_weights(W: sparse.csr_matrix) -> sparse.csr_matrix:
    deg = np.asarray(W.sum(axis=1)).ravel()
    L = (sparse.diags(deg) - W).tocsr()
    L.sort_indices()
    return L


def _robust(
    pts: np.ndarray, n_neighbors: int, areas: np.ndarray, spacing: float, n_boundary: int
) -> LaplacianOperator:
    try:
        import robust_laplacian
    except ImportError as exc:  # pragma: no cover - depends on the extra
        raise HKSError(
            "method='robust' needs the optional robust-laplacian package "
            "(pip install 'hks-service[robust]')"
        ) from exc
    L, M = robust_laplacian.point_cloud_laplacian(pts, n_neighbors=max(n_neighbors, 30))
    L = sparse.csr_matrix(L)
    L.sort_indices()
    m = np.asarray(M.diagonal()).ravel()
    return LaplacianOperator(
        L=L,
        M=sparse.diags(m).todia(),
        areas=m,
        spacing=spacing,
        t=float("nan"),
        method="robust",
        n_boundary=n_boundary,
        mean_degree=float(L.nnz / pts.shape[0] - 1),
        points=pts,
    )


def _as_points(points: np.ndarray) -> np.ndarray:
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise HKSError(f"points must have shape (n, 3), got {pts.shape}", shape=pts.shape)
    if not np.all(np.isfinite(pts)):
        raise HKSError("points contain NaN or Inf")
    return pts
