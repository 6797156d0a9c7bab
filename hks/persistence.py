"""0-dimensional persistence of superlevel sets of a function on a graph.

Sweep the threshold ``s`` down from ``max f``: the superlevel set ``{f >= s}``
of the neighbour graph gains components at local maxima and loses them when two
meet.  By the elder rule the younger component (lower maximum) dies at the
value of the merging vertex, so every local maximum ``x`` gets a pair
``(birth, death) = (f(x), f(saddle))`` and a persistence ``birth - death``; the
oldest maximum of each connected component never dies (persistence ``inf``).
Persistence is what separates the few maxima that mean something (a cube's
corners) from the many one-ring maxima that random sampling and noise produce.

The graph is the *symmetrised* kNN graph: with a directed kNN two nearby points
may each lack the other in their lists and both count as maxima.

Ties in ``f`` are broken by index (of two equal values the smaller index is
higher), as :func:`hks.features.one_ring_maxima` does, so every result is
deterministic.

The sweep is the ToMATo merge loop (Chazal, Guibas, Oudot & Skrba 2013):
each vertex attaches to its highest processed neighbour's cluster, and two
clusters that meet merge if the younger's prominence so far is below ``tau``.
``tau = inf`` gives the full persistence diagram; a finite ``tau`` gives the
segmentation of :mod:`hks.segmentation`.

:func:`maxima_of` is what the service's ``GET .../maxima`` reports: for one scale
of an analysed cloud, each maximum's sample (``point_index``), its sub-sample
``position`` (:func:`refine_maxima`: an HKS peak fit fused with the sharp
features of the surface; a cube's corners to 0.031 of an edge of 2 at 1 % noise,
against 0.101 for the samples), its persistence and the scale range over which
it persists (:func:`track_maxima`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numba import njit
from scipy import sparse
from scipy.spatial import cKDTree

from .errors import HKSError
from .neighbors import neighborhood_pca

if TYPE_CHECKING:  # the pipeline does not import this module; avoid the cycle at run time
    from .cleaning import PointCloud
    from .pipeline import AnalysisResult


@dataclass(frozen=True)
class PersistenceDiagram:
    """Every local maximum of ``f`` with its birth, death and persistence.

    Rows are sorted by decreasing persistence, then decreasing birth, then
    increasing index, so row 0 is the global maximum.

    Attributes
    ----------
    maxima : ndarray of shape (m,), int64
        Point index of each local maximum (over the symmetric graph).
    birth : ndarray of shape (m,)
        ``f`` at the maximum.
    death : ndarray of shape (m,)
        ``f`` at the vertex where its component merged into an elder one;
        ``-inf`` for the oldest maximum of each connected component.
    persistence : ndarray of shape (m,)
        ``birth - death`` (``>= 0``; ``inf`` for the essential maxima).
    saddle : ndarray of shape (m,), int64
        Index of the merging vertex, ``-1`` for essential maxima.
    merged_into : ndarray of shape (m,), int64
        Point index of the elder maximum it merged into, ``-1`` if essential.
    value_range : float
        ``max f - min f``: the natural unit of persistence for relative cuts.
    """

    maxima: np.ndarray
    birth: np.ndarray
    death: np.ndarray
    persistence: np.ndarray
    saddle: np.ndarray
    merged_into: np.ndarray
    value_range: float

    def __len__(self) -> int:
        return int(self.maxima.shape[0])

    @property
    def relative_persistence(self) -> np.ndarray:
        """Persistence over the value range, ``inf`` kept: comparable between shapes.

        Returns
        -------
        ndarray of shape (m,)
        """
        return self.persistence / (self.value_range if self.value_range > 0 else 1.0)

    def top(self, count: int) -> PersistenceDiagram:
        """The ``count`` most persistent maxima."""
        return self._take(np.arange(min(max(int(count), 0), len(self))))

    def _take(self, rows: np.ndarray) -> PersistenceDiagram:
        return PersistenceDiagram(
            self.maxima[rows],
            self.birth[rows],
            self.death[rows],
            self.persistence[rows],
            self.saddle[rows],
            self.merged_into[rows],
            self.value_range,
        )


def symmetric_graph(neighbors: np.ndarray | sparse.spmatrix) -> sparse.csr_matrix:
    """Symmetrised, loop-free neighbour graph as a CSR pattern.

    Parameters
    ----------
    neighbors : ndarray of shape (n, k) or sparse matrix of shape (n, n)
        kNN indices (as ``AnalysisResult.neighbors``; entries ``< 0`` are
        ignored) or any adjacency matrix.

    Returns
    -------
    graph : scipy.sparse.csr_matrix of shape (n, n), int8
        ``graph[i, j] = 1`` iff ``j`` is a neighbour of ``i`` or ``i`` of ``j``;
        indices sorted within each row.  A graph this function returned is
        returned as is, so callers may pass either.
    """
    if sparse.isspmatrix_csr(neighbors) and _is_symmetric_pattern(neighbors):
        return neighbors
    if sparse.issparse(neighbors):
        a = sparse.coo_matrix(neighbors)
        n = a.shape[0]
        if a.shape != (n, n):
            raise HKSError(f"the adjacency must be square, got {a.shape}", shape=a.shape)
        rows, cols = a.row.astype(np.int64), a.col.astype(np.int64)
    else:
        nb = np.asarray(neighbors)
        if nb.ndim != 2 or not np.issubdtype(nb.dtype, np.integer):
            raise HKSError("neighbors must be an integer array of shape (n, k)")
        n = nb.shape[0]
        rows = np.repeat(np.arange(n, dtype=np.int64), nb.shape[1])
        cols = nb.ravel().astype(np.int64)
        if cols.size and cols.max(initial=-1) >= n:
            raise HKSError("neighbour index out of range", n_points=n)
    keep = (cols >= 0) & (rows != cols)
    rows, cols = rows[keep], cols[keep]
    data = np.ones(2 * rows.size, dtype=np.int8)
    g = sparse.csr_matrix(
        (data, (np.concatenate([rows, cols]), np.concatenate([cols, rows]))), shape=(n, n)
    )
    g.sum_duplicates()
    g.data[:] = 1
    g.sort_indices()
    return g


def smooth_on_graph(
    values: np.ndarray,
    graph: np.ndarray | sparse.spmatrix,
    *,
    steps: int = 1,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """Average ``values`` over each closed neighbourhood, ``steps`` times.

    A smooth function evaluated at noisy sample positions has its sample-level
    maxima at the points pushed outwards by the noise, not at the points nearest
    the feature; one or two averaging steps remove that bias (on a cube with
    noise 1 % of the edge the worst corner error of the large-t HKS maxima fell
    from 0.07 to 0.04 edge units) and leave the persistent structure intact.

    Parameters
    ----------
    values : ndarray of shape (n,) or (n, m)
    graph : ndarray of shape (n, k) or sparse matrix of shape (n, n)
    steps : int
        Number of averaging passes (0 returns a float copy).
    weights : ndarray of shape (n,), optional
        Per-point weights of the average, e.g. the mass (point areas), so that
        the result is a local area average independent of the sampling density.

    Returns
    -------
    smoothed : ndarray of the shape of ``values``
    """
    v = np.array(values, dtype=np.float64)
    if steps < 0:
        raise HKSError("steps must be non-negative", steps=steps)
    if steps == 0:
        return v
    g = symmetric_graph(graph)
    n = g.shape[0]
    if v.shape[0] != n:
        raise HKSError(f"the graph has {n} vertices but values has {v.shape[0]}")
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (n,) or np.any(~np.isfinite(w)) or np.any(w <= 0):
        raise HKSError("weights must be positive and of shape (n,)")
    A = (g.astype(np.float64) + sparse.identity(n, format="csr")) @ sparse.diags(w)
    A = sparse.csr_matrix(A)
    norm = np.asarray(A.sum(axis=1)).ravel()
    for _ in range(int(steps)):
        v = (A @ v) / (norm if v.ndim == 1 else norm[:, None])
    return v


def sweep_order(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices from highest to lowest, ties by increasing index, and their ranks.

    Returns
    -------
    order : ndarray of shape (n,), int64
        ``order[r]`` is the vertex processed ``r``-th.
    rank : ndarray of shape (n,), int64
        Inverse permutation: a smaller rank is a higher vertex.
    """
    v = np.asarray(values, dtype=np.float64)
    order = np.lexsort((np.arange(v.shape[0]), -v)).astype(np.int64)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.shape[0], dtype=np.int64)
    return order, rank


@njit(cache=True)
def _find(parent: np.ndarray, x: int) -> int:
    root = x
    while parent[root] != root:
        root = parent[root]
    while parent[x] != root:  # path compression keeps later finds O(1)
        nxt = parent[x]
        parent[x] = root
        x = nxt
    return root


@njit(cache=True)
def _merge_sweep(
    values: np.ndarray,
    order: np.ndarray,
    rank: np.ndarray,
    indptr: np.ndarray,
    indices: np.ndarray,
    tau: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ToMATo's sweep; returns (root of every vertex, saddle, merged_into) per vertex.

    A cluster's root is always its highest vertex (the elder survives every
    union), so ``root == vertex`` marks a surviving maximum.
    """
    n = values.shape[0]
    parent = np.full(n, -1, dtype=np.int64)
    saddle = np.full(n, -1, dtype=np.int64)
    merged_into = np.full(n, -1, dtype=np.int64)
    for r in range(n):
        v = order[r]
        # attach to the highest processed neighbour (the discrete gradient)
        best = -1
        for p in range(indptr[v], indptr[v + 1]):
            u = indices[p]
            if rank[u] < r and (best < 0 or rank[u] < rank[best]):
                best = u
        if best < 0:
            parent[v] = v  # a new local maximum is born
            continue
        parent[v] = _find(parent, best)
        for p in range(indptr[v], indptr[v + 1]):
            u = indices[p]
            if rank[u] >= r:
                continue
            ru = _find(parent, u)
            rv = _find(parent, v)
            if ru == rv:
                continue
            # elder rule: the lower root dies here, if its prominence is below tau
            if rank[ru] < rank[rv]:
                elder, younger = ru, rv
            else:
                elder, younger = rv, ru
            if values[younger] - values[v] < tau:
                parent[younger] = elder
                saddle[younger] = v
                merged_into[younger] = elder
    roots = np.empty(n, dtype=np.int64)
    for v in range(n):
        roots[v] = _find(parent, v)
    return roots, saddle, merged_into


def _prepare(
    values: np.ndarray, graph: np.ndarray | sparse.spmatrix
) -> tuple[np.ndarray, sparse.csr_matrix]:
    v = np.ascontiguousarray(values, dtype=np.float64)
    if v.ndim != 1:
        raise HKSError(f"values must have shape (n,), got {v.shape}", shape=v.shape)
    if not np.all(np.isfinite(v)):
        raise HKSError("values contain NaN or Inf")
    g = symmetric_graph(graph)
    if g.shape[0] != v.shape[0]:
        raise HKSError(
            f"the graph has {g.shape[0]} vertices but values has {v.shape[0]}",
            n_graph=g.shape[0],
            n_values=v.shape[0],
        )
    return v, g


def _is_symmetric_pattern(g: sparse.csr_matrix) -> bool:
    # recognises what symmetric_graph builds (int8 pattern, sorted, no diagonal);
    # anything else is re-symmetrised, which gives the same pattern
    return bool(
        g.dtype == np.int8
        and g.has_sorted_indices
        and (g != g.T).nnz == 0
        and not g.diagonal().any()
    )


def merge_sweep(
    values: np.ndarray, graph: np.ndarray | sparse.spmatrix, *, tau: float = np.inf
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the superlevel-set sweep; the shared core of persistence and segmentation.

    Parameters
    ----------
    values : ndarray of shape (n,)
    graph : ndarray of shape (n, k) or sparse matrix of shape (n, n)
        kNN indices or adjacency; symmetrised with :func:`symmetric_graph`.
    tau : float
        Merge threshold on prominence; ``inf`` merges everything.

    Returns
    -------
    roots : ndarray of shape (n,), int64
        The surviving maximum whose cluster each vertex ends in.
    saddle, merged_into : ndarray of shape (n,), int64
        For each vertex that was born as a maximum and died, the merging vertex
        and the elder maximum; ``-1`` elsewhere.
    """
    v, g = _prepare(values, graph)
    if not tau > 0:
        raise HKSError("tau must be positive", tau=tau)
    order, rank = sweep_order(v)
    return _merge_sweep(
        v, order, rank, g.indptr.astype(np.int64), g.indices.astype(np.int64), float(tau)
    )


def persistence_diagram(
    values: np.ndarray, graph: np.ndarray | sparse.spmatrix
) -> PersistenceDiagram:
    """0-dimensional persistence of the superlevel sets of ``values`` on ``graph``.

    Parameters
    ----------
    values : ndarray of shape (n,)
        The function, e.g. one column of the HKS.
    graph : ndarray of shape (n, k) or sparse matrix of shape (n, n)
        kNN indices or adjacency; symmetrised with :func:`symmetric_graph`
        (pass the result of that function to avoid redoing it per call).

    Returns
    -------
    PersistenceDiagram
        One row per local maximum of the symmetric graph; persistence ``>= 0``
        and ``inf`` for one maximum per connected component.
    """
    v, g = _prepare(values, graph)
    order, rank = sweep_order(v)
    n = v.shape[0]
    if n == 0:
        raise HKSError("values is empty")
    roots, saddle, merged_into = _merge_sweep(
        v, order, rank, g.indptr.astype(np.int64), g.indices.astype(np.int64), np.inf
    )
    is_max = (saddle >= 0) | (roots == np.arange(n))
    maxima = np.flatnonzero(is_max).astype(np.int64)
    birth = v[maxima]
    s = saddle[maxima]
    death = np.where(s >= 0, v[np.maximum(s, 0)], -np.inf)
    pers = np.where(s >= 0, birth - death, np.inf)
    # decreasing persistence, then decreasing birth, then the vertex order's tie-break
    rows = np.lexsort((rank[maxima], -birth, -pers))
    return PersistenceDiagram(
        maxima=maxima[rows],
        birth=birth[rows],
        death=death[rows],
        persistence=pers[rows],
        saddle=s[rows],
        merged_into=merged_into[maxima][rows],
        value_range=float(v.max() - v.min()),
    )


def largest_gap_count(
    persistence: np.ndarray, *, min_count: int = 1, max_count: int | None = None
) -> int:
    """How many maxima lie above the largest gap of the sorted persistences.

    The essential maxima (``inf``) are always counted; the gap is searched
    among the finite persistences, the last one dropping to 0.  (Letting an
    essential maximum stand for the value range instead made the drop after
    the global maximum win whenever the real features had less than half the
    range, e.g. a cube's corners at ~0.45.)

    Parameters
    ----------
    persistence : ndarray of shape (m,)
        Sorted decreasing (as in :class:`PersistenceDiagram`).
    min_count, max_count : int
        Bounds on the answer.

    Returns
    -------
    count : int
        Ties go to the smaller count.
    """
    p = np.asarray(persistence, dtype=np.float64)
    if p.shape[0] == 0:
        return 0
    n_inf = int(np.count_nonzero(np.isinf(p)))
    q = p[n_inf:]
    count = n_inf
    if q.size:
        drops = q - np.append(q[1:], 0.0)
        count = n_inf + 1 + int(np.argmax(drops))
    lo = max(int(min_count), 1)
    count = max(count, min(lo, p.shape[0]))
    if max_count is not None:
        count = min(count, max(int(max_count), n_inf, 1))
    return count


def persistent_maxima(
    diagram: PersistenceDiagram,
    *,
    min_persistence: float | None = None,
    relative: bool = False,
    limit: int | None = None,
    cut: str = "threshold",
) -> PersistenceDiagram:
    """The maxima that matter: cut the diagram by a threshold or at its largest gap.

    Parameters
    ----------
    diagram : PersistenceDiagram
    min_persistence : float, optional
        Keep ``persistence >= min_persistence`` (``cut="threshold"``); in units of
        the value range when ``relative``.  ``None`` keeps everything.
    relative : bool
        Read ``min_persistence`` as a fraction of ``diagram.value_range``.
    limit : int, optional
        At most this many (the most persistent).
    cut : {"threshold", "gap"}
        ``"gap"`` keeps the maxima above the largest gap of the persistences
        (see :func:`largest_gap_count`), ignoring ``min_persistence``.

    Returns
    -------
    PersistenceDiagram
        A prefix of ``diagram`` (it is sorted by persistence).
    """
    if cut == "gap":
        count = largest_gap_count(diagram.persistence)
    elif cut == "threshold":
        if min_persistence is None:
            count = len(diagram)
        else:
            thr = min_persistence * (diagram.value_range if relative else 1.0)
            count = int(np.count_nonzero(diagram.persistence >= thr))
    else:
        raise HKSError(f"unknown cut {cut!r}; use threshold or gap", cut=cut)
    if limit is not None:
        if limit < 0:
            raise HKSError("limit must be non-negative", limit=limit)
        count = min(count, int(limit))
    return diagram.top(count)


@dataclass(frozen=True)
class MaximumTrack:
    """One persistent maximum followed across consecutive scales.

    Attributes
    ----------
    scales : ndarray of shape (s,), int64
        Consecutive scale indices (columns of the signature) it persists over.
    points : ndarray of shape (s,), int64
        The maximum's point at each of those scales (it may drift a little).
    persistence : ndarray of shape (s,)
        Its relative persistence (over the value range) at each scale; ``inf``
        while it is the global maximum.
    """

    scales: np.ndarray
    points: np.ndarray
    persistence: np.ndarray

    @property
    def first_scale(self) -> int:
        return int(self.scales[0])

    @property
    def last_scale(self) -> int:
        return int(self.scales[-1])

    @property
    def length(self) -> int:
        """Number of scales it persists over."""
        return int(self.scales.shape[0])

    @property
    def point(self) -> int:
        """The representative point: where it was most persistent (first such scale)."""
        fin = np.where(np.isfinite(self.persistence), self.persistence, np.inf)
        return int(self.points[int(np.argmax(fin))])


def track_maxima(
    signature: np.ndarray,
    graph: np.ndarray | sparse.spmatrix,
    *,
    min_persistence: float = 0.05,
    scales: np.ndarray | None = None,
) -> list[MaximumTrack]:
    """Follow the persistent maxima of every scale of a multi-scale signature.

    At each scale the maxima with relative persistence ``>= min_persistence``
    are kept.  A maximum at scale ``s + 1`` continues the track of the maximum
    at scale ``s`` whose basin (the ToMATo cluster at that threshold) contains
    it; if several land in one basin the most persistent continues and the others
    start new tracks.  Basins, not Euclidean distances, decide, so the rule needs
    no length scale and follows maxima that drift along ridges.

    Parameters
    ----------
    signature : ndarray of shape (n, n_scales)
    graph : ndarray of shape (n, k) or sparse matrix of shape (n, n)
    min_persistence : float
        Relative persistence (fraction of that scale's value range) a maximum
        needs to count.
    scales : ndarray of shape (s,), optional
        Column indices to use, ascending (default all).

    Returns
    -------
    tracks : list of MaximumTrack
        Sorted by decreasing length, then by decreasing best persistence, then
        by first scale and point.
    """
    H = np.asarray(signature, dtype=np.float64)
    if H.ndim != 2:
        raise HKSError(f"signature must have shape (n, n_scales), got {H.shape}")
    cols = np.arange(H.shape[1]) if scales is None else np.asarray(scales, dtype=np.int64)
    if cols.size and (np.any(np.diff(cols) <= 0) or cols[0] < 0 or cols[-1] >= H.shape[1]):
        raise HKSError("scales must be ascending column indices of the signature")
    if not min_persistence > 0:
        raise HKSError("min_persistence must be positive", min_persistence=min_persistence)
    g = symmetric_graph(graph)
    open_tracks: dict[int, list[tuple[int, int, float]]] = {}  # current point -> history
    done: list[list[tuple[int, int, float]]] = []
    prev_roots: np.ndarray | None = None
    for c in cols:
        v = H[:, c]
        dg = persistence_diagram(v, g)
        kept = persistent_maxima(dg, min_persistence=min_persistence, relative=True)
        rng = dg.value_range if dg.value_range > 0 else 1.0
        tau = min_persistence * rng
        roots, _, _ = merge_sweep(v, g, tau=tau)
        new_tracks: dict[int, list[tuple[int, int, float]]] = {}
        claimed: set[int] = set()
        for x, p in zip(kept.maxima.tolist(), kept.persistence.tolist(), strict=True):
            hist = None
            if prev_roots is not None:
                # the previous scale's maximum whose basin holds x
                owner = int(prev_roots[x])
                if owner in open_tracks and owner not in claimed:
                    claimed.add(owner)
                    hist = open_tracks[owner]
            hist = [] if hist is None else hist
            hist.append((int(c), int(x), p / rng))
            new_tracks[int(x)] = hist
        done.extend(h for owner, h in open_tracks.items() if owner not in claimed)
        open_tracks = new_tracks
        prev_roots = roots
    done.extend(open_tracks.values())
    tracks = [
        MaximumTrack(
            scales=np.array([h[0] for h in hist], dtype=np.int64),
            points=np.array([h[1] for h in hist], dtype=np.int64),
            persistence=np.array([h[2] for h in hist]),
        )
        for hist in done
    ]
    tracks.sort(
        key=lambda tr: (
            -tr.length,
            -float(np.max(tr.persistence)),
            tr.first_scale,
            int(tr.points[0]),
        )
    )
    return tracks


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
# Sharp: the mean of ``c_h`` and ``x_q`` in the pinned directions, ``c_h`` along an
# edge: worst corner 0.025 on average, 0.031 at most (10 seeds, all 80 corners
# classified "corner").  Smooth: ``c_h`` moved along the normal onto a quadratic
# fit of the surface (the peak fit does not resolve the normal direction): the
# tips of an ellipsoid 2 x 1 x 1 to 0.01 (samples 0.015, the fit alone 0.05), the
# rounded corners of a box with fillet radius 0.5 to 0.03 (samples 0.045).
# Limitation: at 1 % noise a fillet of radius below ~5 spacings passes for a sharp
# corner, and the position lies between the rounded tip and the virtual corner
# (fillet 0.25 = 5 spacings: 0.08 from the tip, samples 0.04).  With too few
# points to fit (a basin of a few points) the position is the sample.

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
    Q = points[np.atleast_1d(nb)]
    mu = Q.mean(axis=0)
    _, vecs = np.linalg.eigh((Q - mu).T @ (Q - mu))
    frame = vecs[:, ::-1]  # u, v (tangent), w (normal)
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
    X = points[patch]
    N, planarity, spread = _patch_normals(points, tree, patch, SNAP_NORMAL_NEIGHBORS)
    flat = planarity <= np.median(planarity)
    surface = _surface_point(points, tree, c_h, SURFACE_NEIGHBORS)
    if np.count_nonzero(flat) < MIN_FIT_POINTS:
        return surface, 1
    Xf, Nf = X[flat], N[flat]
    noise = float(np.median(spread[flat]))
    w = np.ones(Xf.shape[0])
    floor = 0.1 * spacing
    for _ in range(5):  # iteratively reweighted: planes that miss the point count less
        ev, V, b = _quadric_directions(Xf, Nf, w, c_h)
        keep = ev >= SNAP_RANK_RATIO * ev[0]
        x = c_h + V[:, keep] @ ((V[:, keep].T @ b) / ev[keep])
        r = np.abs(np.einsum("ij,ij->i", Nf, x - Xf))
        s = max(1.4826 * float(np.median(r)), floor)
        w = 1.0 / (1.0 + (r / (2.0 * s)) ** 2)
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
        pos = c_h + 0.5 * (U @ (U.T @ (x_q - c_h)))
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
        Basin of every point (e.g. ``merge_sweep(...)[0]``); each maximum uses
        only points of its own basin, so two close maxima do not pull on each
        other.  Default: every point.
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


# --- the maxima of one scale, as the service reports them --------------------------

LARGE_T_FRACTION = 0.75
"""Default scale of :func:`maxima_of`: three quarters of the way up the log-spaced
times.  On a cube the corners are the persistent maxima from about a quarter of the
default range to its end (the 8th/9th persistence ratio is ~100 over that span);
three quarters sits well inside it and is what "large t" means in the tests."""

TRACK_SCALES = 20
"""Scales (log-evenly spaced columns) over which :func:`maxima_of` tracks maxima to
give each its scale range."""

MaximaKind = Literal["persistent", "one_ring"]
Cut = Literal["threshold", "gap"]


@dataclass(frozen=True)
class Maxima:
    """Maxima of the HKS at one scale: sample, refined position, persistence, scales.

    Rows are sorted by decreasing persistence (``kind="persistent"``) or value
    (``kind="one_ring"``); row 0 is the global maximum in both.

    Attributes
    ----------
    point_index : ndarray of shape (m,), int64
        The sample that is the graph maximum (an index into the analysed cloud),
        for clients that speak in point indices.
    position : ndarray of shape (m, 3)
        Sub-sample position in the analysed (centred) cloud's frame; see
        :func:`refine_maxima`.  Equal to the sample's coordinates when not refined.
    value : ndarray of shape (m,)
        The HKS at the sample (unsmoothed).
    persistence : ndarray of shape (m,)
        Persistence of the (smoothed) HKS, ``inf`` for the global maximum.
    relative_persistence : ndarray of shape (m,)
        ``persistence / value_range`` (``inf`` kept): comparable between clouds.
    scale_range : ndarray of shape (m, 2)
        First and last time of the maximum's track across scales (see
        :func:`track_maxima`); ``nan`` when it was not tracked.
    snap : ndarray of shape (m,), int64
        How the position was made, ``SNAP_KINDS[snap + 1]``: -1 sample, 0 HKS
        fit only, 1 on a smooth surface, 2 on a sharp edge, 3 a sharp corner.
    scale : int
        Column of the signature.
    time : float
        Its time ``t``.
    """

    point_index: np.ndarray
    position: np.ndarray
    value: np.ndarray
    persistence: np.ndarray
    relative_persistence: np.ndarray
    scale_range: np.ndarray
    snap: np.ndarray
    scale: int
    time: float

    def __len__(self) -> int:
        return int(self.point_index.shape[0])

    @property
    def kinds(self) -> list[str]:
        """``SNAP_KINDS`` name of each row's position."""
        return [SNAP_KINDS[int(s) + 1] for s in self.snap.tolist()]

    def records(self, cloud: PointCloud | None = None) -> list[dict[str, Any]]:
        """JSON-ready rows, with ``input_index`` and input-frame ``xyz`` given the cloud.

        Parameters
        ----------
        cloud : PointCloud, optional
            The analysed cloud (``AnalysisResult.cloud``): adds ``input_index``
            (the point's row in the uploaded file) and turns ``xyz`` into input
            coordinates (``position + offset``).  Without it ``xyz`` is in the
            analysed frame.

        Returns
        -------
        list of dict
            ``point_index, input_index (with cloud), xyz, value, persistence,
            relative_persistence (None for inf), scale_range ([t_first, t_last] or
            None), kind``; ``persistence`` is ``None`` for the global maximum
            (JSON has no infinity).
        """
        offset = np.zeros(3) if cloud is None else np.asarray(cloud.offset, dtype=np.float64)
        out: list[dict[str, Any]] = []
        for i in range(len(self)):
            p, rp = float(self.persistence[i]), float(self.relative_persistence[i])
            sr = self.scale_range[i]
            row: dict[str, Any] = {"point_index": int(self.point_index[i])}
            if cloud is not None:
                row["input_index"] = int(cloud.input_index[self.point_index[i]])
            row.update(
                {
                    "xyz": (self.position[i] + offset).tolist(),
                    "value": float(self.value[i]),
                    "persistence": p if math.isfinite(p) else None,
                    "relative_persistence": rp if math.isfinite(rp) else None,
                    "scale_range": sr.tolist() if np.all(np.isfinite(sr)) else None,
                    "kind": SNAP_KINDS[int(self.snap[i]) + 1],
                }
            )
            out.append(row)
        return out


def scale_of(times: np.ndarray, *, scale: int | None = None, t: float | None = None) -> int:
    """The signature column for a scale index or a time (nearest in log), default large t.

    Raises
    ------
    HKSError
        Both given, an index out of range, or a non-positive ``t``.
    """
    T = np.asarray(times, dtype=np.float64)
    if scale is not None and t is not None:
        raise HKSError("give scale or t, not both")
    if scale is not None:
        if not 0 <= int(scale) < T.shape[0]:
            raise HKSError(f"scale must be in [0, {T.shape[0]})", scale=scale)
        return int(scale)
    if t is not None:
        if not t > 0:
            raise HKSError("t must be positive", t=t)
        return int(np.argmin(np.abs(np.log(T) - math.log(t))))
    return round(LARGE_T_FRACTION * (T.shape[0] - 1))


def maxima_of(
    result: AnalysisResult,
    *,
    scale: int | None = None,
    t: float | None = None,
    kind: MaximaKind = "persistent",
    min_persistence: float | None = None,
    relative: bool = False,
    limit: int | None = None,
    cut: Cut = "threshold",
    smoothing_steps: int = 1,
    refine: bool = True,
    snap: bool = True,
    track: bool = True,
    track_min_persistence: float = 0.02,
) -> Maxima:
    """Maxima of the HKS of an analysed cloud at one scale (what ``GET .../maxima`` serves).

    Parameters
    ----------
    result : AnalysisResult
    scale, t : int or float, optional
        The column, or the time nearest in log; default :data:`LARGE_T_FRACTION`.
    kind : {"persistent", "one_ring"}
        ``"persistent"``: maxima of the HKS smoothed by ``smoothing_steps``
        area-weighted neighbourhood averages, by decreasing persistence (on random
        samples raw one-ring maxima are many and spurious; one step removes the
        sample-level bias of the *detection* without moving the corners' basins).
        ``"one_ring"``: every one-ring maximum of the raw HKS over the symmetric
        graph, by decreasing value (persistence given too).
    min_persistence, relative, limit, cut
        As :func:`persistent_maxima` (``cut="gap"`` keeps the maxima above the
        largest persistence gap); ``limit`` also applies to ``"one_ring"``.
    smoothing_steps : int
    refine : bool
        Sub-sample positions (:func:`refine_maxima`, about 3 ms a maximum);
        ``False`` reports the samples.
    snap : bool
        Fuse the HKS peak fit with the geometry (see :func:`refine_maxima`);
        ``False``: the peak fit alone.
    track : bool
        Give each maximum its scale range by tracking over :data:`TRACK_SCALES`
        scales (about 0.3 s at 10k points).
    track_min_persistence : float
        Relative persistence a maximum needs at a scale to be tracked there.

    Returns
    -------
    Maxima
    """
    if kind not in ("persistent", "one_ring"):
        raise HKSError(f"unknown kind {kind!r}; use persistent or one_ring", kind=kind)
    col = scale_of(result.times, scale=scale, t=t)
    g = symmetric_graph(result.neighbors)
    raw = np.asarray(result.signature[:, col], dtype=np.float64)
    mass = np.asarray(result.mass, dtype=np.float64)
    steps = smoothing_steps if kind == "persistent" else 0
    field = smooth_on_graph(raw, g, steps=steps, weights=mass)
    dg = persistence_diagram(field, g)
    if kind == "persistent":
        kept = persistent_maxima(
            dg, min_persistence=min_persistence, relative=relative, limit=limit, cut=cut
        )
    else:
        by_value = np.lexsort((dg.maxima, -dg.birth))
        kept = dg._take(by_value)
        if limit is not None:
            kept = kept.top(int(limit))
    idx = kept.maxima
    pos = result.cloud.points[idx].copy()
    how = np.full(idx.shape[0], -1, dtype=np.int64)
    if refine and idx.size:
        finite = kept.persistence[np.isfinite(kept.persistence)]
        tau = float(finite.min()) if finite.size else np.inf
        tau = max(tau, np.finfo(np.float64).tiny) if kind == "persistent" else np.inf
        roots, _, _ = merge_sweep(field, g, tau=tau)
        pos, how = refine_maxima(result.cloud.points, raw, idx, labels=roots, mass=mass, snap=snap)
    ranges = np.full((idx.shape[0], 2), np.nan)
    if track and idx.size:
        ranges = _scale_ranges(result, g, idx, col, steps, mass, track_min_persistence)
    rng = dg.value_range if dg.value_range > 0 else 1.0
    return Maxima(
        point_index=idx,
        position=pos,
        value=raw[idx],
        persistence=kept.persistence,
        relative_persistence=kept.persistence / rng,
        scale_range=ranges,
        snap=how,
        scale=col,
        time=float(result.times[col]),
    )


def _scale_ranges(
    result: AnalysisResult,
    g: sparse.csr_matrix,
    idx: np.ndarray,
    col: int,
    steps: int,
    mass: np.ndarray,
    min_persistence: float,
) -> np.ndarray:
    """``[t_first, t_last]`` of the track through each maximum at column ``col``."""
    T = result.times.shape[0]
    cols = np.unique(
        np.concatenate([np.round(np.linspace(0, T - 1, TRACK_SCALES)), [col]]).astype(np.int64)
    )
    H = smooth_on_graph(result.signature[:, cols], g, steps=steps, weights=mass)
    tracks = track_maxima(H, g, min_persistence=min_persistence)
    at = int(np.flatnonzero(cols == col)[0])
    where: dict[int, MaximumTrack] = {}
    for tr in tracks:
        hit = np.flatnonzero(tr.scales == at)
        if hit.size:
            where.setdefault(int(tr.points[hit[0]]), tr)
    out = np.full((idx.shape[0], 2), np.nan)
    times = result.times[cols]
    for i, x in enumerate(idx.tolist()):
        found = where.get(int(x))
        if found is not None:
            out[i] = (times[found.first_scale], times[found.last_scale])
    return out
