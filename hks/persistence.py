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
higher), as :func:`hks.one_ring.one_ring_maxima` does, so every result is
deterministic.

The sweep is the ToMATo merge loop (Chazal, Guibas, Oudot & Skrba 2013):
each vertex attaches to its highest processed neighbour's cluster, and two
clusters that meet merge if the younger's prominence so far is below ``tau``.
``tau = inf`` gives the full persistence diagram; a finite ``tau`` gives the
segmentation of :mod:`hks.segmentation`.

Sub-sample positions of maxima are :mod:`hks.refinement`'s; the maxima of one
scale as the service reports them, :mod:`hks.shape_analysis`'s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numba import njit
from scipy import sparse

from .errors import HKSError

if TYPE_CHECKING:  # the pipeline does not import this module; avoid the cycle at run time
    pass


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
