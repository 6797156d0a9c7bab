"""Which neighbours of a point lie on its own sheet of the surface.

A Euclidean ball around a point on a thin wall (a washer, a tray, sheet metal)
holds points of *both* faces of the wall once the wall is thinner than the
ball.  Then the local Delaunay star interleaves the two sides (the area halves),
the PCA plane and the Gaussian kernel couple points that are far apart along
the surface, and the operator is wrong whatever the density.

The remedy here: a small kNN graph whose edges do not cross a wall, and, per
point, a Dijkstra bounded to the neighbourhood in question.  A neighbour ``q``
of ``p`` is *surface-connected* when the graph distance satisfies
``d_G(p, q) <= KAPPA |p - q| + slack``: on a smooth sheet the graph distance
over-estimates the straight line by 10-20 % and across a 90 degree crease by at
most sqrt(2) (the two legs of the right angle against the hypotenuse), so both
stay connected, while a point on the opposite face of a wall is only reached
around the rim, far longer than the wall thickness.  The Euclidean distances
themselves are kept for the kernel (exact on smooth parts); only membership
changes.

On a wall about two spacings thick the patch of a point is a slab of two
layers: there the frame is the plane of the point's own layer
(:func:`_layer_planes`), and every point of the other layer is across,
whatever its own normal (:func:`layer_offsets`, :func:`in_layer`): for the
stars and the kernel.  Not for the graph: cut there too (before it is built,
and on the final frames) it helped the washer of docs/accuracy.md (5.59 ->
3.70 %) but cost ``abc3.stl`` (walls 2.9 spacings) 1.18 -> 4.24 %, area
1.006 -> 1.017.  The kernel's distances are lengthened where
the graph goes around a rim (:func:`_around_a_detour`).

The graph: each point's ``GRAPH_NEIGHBORS`` nearest neighbours and the nearest
in each tangent sector, minus the edges that :func:`other_sheet` puts across a
wall; a sector's nearest must not run along the normal of an end with a clear
plane (it would jump straight across a wall; an edge along a face or over a
crease does not).  Symmetrised (union), weighted by length.  A sector edge
from a point without a plane (a box's corner, where the patch holds two
faces and the other shell) stays only where the rest of the graph gives it
a detour: a bridge across a wall has none (:func:`_without_bridges_across`).

All of this runs only near a wall.  A cheap test on every cloud
(:func:`find_walls`: pairs that see each other off their planes, clear of
the noise) finds the points that see the other face of a wall; the sheet
split, the graph and the Dijkstra run on those and a few kNN rings around
them (:func:`same_sheet`, :func:`restrict_to_sheet`); walls a little
thicker than the kNN patch but inside the kernel's reach are found on the
kernel's own pairs (:func:`walls_at_reach`).  On a cloud without a wall the
operator is the plain kNN one, bit for bit.

Everything is deterministic: the kNN lists are sorted by (distance, index) and
Dijkstra's ties are broken by index.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numba import njit, prange
from scipy import sparse

from .neighbors import LocalFrames, neighborhood_pca

GRAPH_NEIGHBORS = 8
SHEET_GAP = 0.5  # a gap along the normal this wide (x 4th-neighbour distance) splits two faces
OPPOSITE_COS = 0.95  # ... and a single neighbour that parallel and that far off is across
FLAT_PLANARITY = 0.1  # smallest / middle PCA variance: a plane, not a crease
PARALLEL_COS = 0.8  # the two faces of a wall have parallel normals; a crease's do not
KAPPA = 1.5  # > sqrt(2): a 90 degree crease stays connected
SECTORS = 6
EDGE_ACROSS_COS = 0.8  # a graph edge this close to a clear plane's normal crosses a wall
SMALL_PCA = 8  # neighbours of the first normal estimate
SLACK = 1.0  # in units of the graph's median edge length
# a point sees a wall when at least this many neighbours are across it from both
# ends: a single pair is what a badly fitted normal fakes (20k points: none on
# the sphere, torus, cylinder, cube; 5 on a block whose walls are 7.8 spacings
# thick, against 15658 on a washer 2 spacings thick)
MIN_ACROSS = 2
# the other face must stand this many times the point's own spread along the
# normal (median |offset| of its 8 nearest) off its plane: noise of 0.4
# spacings (cubes of 10k points, sigma 1 % of the edge, seeds 0-4) faked 336
# wall points with no clearance, 0-5 with 6, none with 8; the walls of a washer
# or a plate 2-3 spacings thick are seen alike with 6 and 12 (20k points)
NOISE_CLEARANCE = 10.0
# the sheet tests run on the points that see a wall and this many kNN rings
# around them: at 3 spacings the kernel (radius 4 spacings) reaches the other
# face from everywhere, but only 15 % of the points have it among their 24
# nearest (plate 3 spacings thick, 20k points: 16.3 % mean error with one ring;
# with planar stars and moment, 12.8 % with two, 10.3 % with three, 10.2 % with
# the tests on every point)
WALL_RINGS = 3
MIN_LAYER = 4  # points of the other face that make a layer in :func:`_second_layer`


def gap_threshold(distances: np.ndarray) -> np.ndarray:
    """Per point, the offset along the normal that separates two faces (SHEET_GAP x d_4)."""
    return SHEET_GAP * distances[:, min(3, distances.shape[1] - 1)]


def other_sheet(
    points: np.ndarray,
    frames: LocalFrames,
    *,
    centers: np.ndarray | None = None,
    neighbors: np.ndarray | None = None,
    distances: np.ndarray | None = None,
) -> np.ndarray:
    """Which neighbours lie on the other face of a thin wall, shape (n, k) of bool.

    Along the normal, a neighbourhood that straddles a wall splits into two
    layers: the offsets ``(q - p).n`` of p's own face cluster around 0, those
    of the opposite face around the thickness, with a gap between.  A gap wider
    than ``SHEET_GAP`` times the point's 4th-neighbour distance, on either side
    of 0, cuts the neighbourhood there; a neighbour beyond the cut is on the
    other sheet when its normal is parallel to p's (|n_p.n_q| > PARALLEL_COS):
    the faces of a wall are parallel, the faces of a crease are not, so creases
    are never cut.  On a smooth sheet the offsets grow continuously and no gap
    opens.  Plus the single pairs of :func:`across_wall`.

    ``centers``, ``neighbors``, ``distances`` (all three) judge other
    neighbour lists (rows of those centres) with the same frames.
    """
    normals = frames.normals
    if neighbors is None or distances is None or centers is None:
        centers, neighbors, distances = (
            np.arange(points.shape[0]),
            frames.neighbors,
            frames.distances,
        )
    n, k = neighbors.shape
    cn = normals[centers]
    z = np.einsum("nkj,nj->nk", points[neighbors] - points[centers][:, None, :], cn)
    zs = np.sort(np.concatenate([z, np.zeros((n, 1))], axis=1), axis=1)
    gaps = np.diff(zs, axis=1)  # gaps[:, i] lies between zs[:, i] and zs[:, i + 1]
    tau = gap_threshold(distances)
    big = gaps > tau[:, None]
    centre = np.argmax(zs == 0.0, axis=1)  # the centre's (first) position in zs
    pos = np.arange(k)[None, :]
    above = big & (pos >= centre[:, None])
    below = big & (pos < centre[:, None])
    hi = np.where(
        above.any(axis=1),
        np.take_along_axis(zs, np.argmax(above, axis=1)[:, None], 1)[:, 0],
        np.inf,
    )
    last_below = k - 1 - np.argmax(below[:, ::-1], axis=1)
    lo = np.where(
        below.any(axis=1), np.take_along_axis(zs, (last_below + 1)[:, None], 1)[:, 0], -np.inf
    )
    parallel = np.abs(np.einsum("nkj,nj->nk", normals[neighbors], cn)) > PARALLEL_COS
    # judged per layer (most of its normals parallel to p's): one badly fitted
    # normal on the far face must not keep a bridge; but near a rim the layer
    # also holds the rim face, whose points lie between the two faces: only
    # those at least half as far off as the layer's parallel ones go
    out = np.zeros((n, k), dtype=np.bool_)
    az = np.abs(z)
    for layer in (z > hi[:, None], z < lo[:, None]):
        cnt = layer.sum(axis=1)
        lp = layer & parallel
        par = lp.sum(axis=1)
        depth = np.where(lp, az, 0.0).sum(axis=1) / np.maximum(par, 1)
        out |= layer & (2 * par > cnt)[:, None] & (az >= 0.5 * depth[:, None])
    out |= across_wall(
        points,
        normals,
        frames.planarity,
        np.repeat(centers, k),
        neighbors.ravel(),
        np.repeat(tau, k),
    ).reshape(n, k)
    return out


def across_wall(
    points: np.ndarray,
    normals: np.ndarray,
    planarity: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    tau: np.ndarray,
) -> np.ndarray:
    """Pairs (rows[i], cols[i]) whose planes are parallel and offset: the two faces of a wall.

    Near a rim the rim face fills the gap of :func:`other_sheet`, but a
    neighbour whose normal is within ~18 degrees of p's (OPPOSITE_COS) and which
    lies off p's plane by more than ``tau`` and a quarter of its distance is
    still across the wall, when both ends have a clear plane (planarity below
    FLAT_PLANARITY): on a smooth sheet the offset is d^2 / 2R while the
    normals turn by d / R, so parallel normals come with offsets below d / 6.
    """
    d = points[cols] - points[rows]
    z = np.abs(np.einsum("ij,ij->i", d, normals[rows]))
    par = np.abs(np.einsum("ij,ij->i", normals[cols], normals[rows])) > OPPOSITE_COS
    # both ends must have a plane: at a crease the PCA normals of neighbours on
    # one face tilt alike and fake an offset (block, 20k points: 5 % of the
    # points before this test)
    flat = (planarity[rows] < FLAT_PLANARITY) & (planarity[cols] < FLAT_PLANARITY)
    return par & flat & (z > tau) & (z > 0.25 * np.linalg.norm(d, axis=1))


def sheet_graph(
    points: np.ndarray, frames: LocalFrames, other: np.ndarray, k: int = GRAPH_NEIGHBORS
) -> sparse.csr_matrix:
    """Symmetric surface graph (edge lengths) without the edges that cross a wall.

    Edges: among each point's neighbours that :func:`other_sheet` does not put
    on the opposite face, the ``k`` nearest, plus the nearest in each of
    ``SECTORS`` angular sectors of the tangent plane.  A plain kNN graph of a
    random sampling has tight clusters whose k nearest are each other: from
    inside, the rest of the surface is reached only by a detour (measured on
    the sphere, 20k points, k=8: graph / straight distance up to 5.6); the
    sector neighbours close those gaps.  An edge that either end puts on the
    other sheet (``other``, :func:`other_sheet`) is dropped.  A sector's
    nearest must not run along the normal of an end with a clear plane
    (:func:`_along_a_flat_normal`): it would jump straight across a wall
    where the own face leaves the sector empty.
    """
    neighbors, e1, e2 = frames.neighbors, frames.e1, frames.e2
    n, kk = neighbors.shape
    k = min(k, kk)
    rows_all = np.repeat(np.arange(n), kk)
    cols_all = neighbors.ravel()
    d_all = points[cols_all] - points[rows_all]
    ok = ~other.ravel()
    # a sector's nearest may be the other face where the own face leaves the
    # sector empty: when it runs along a clear plane's normal the sector gets
    # no edge (the k nearest are judged by other_sheet alone).  Not the next
    # one instead: that is the other face again, a little more oblique (washer
    # 2 spacings thick, 20k points: 400 graph edges between its two faces
    # without the test, 515 when the sector took its next, cos 0.76-0.79 to
    # the normal against the test's 0.8)
    tau = gap_threshold(frames.distances)
    ang = np.arctan2(
        np.einsum("ij,ij->i", d_all, e2[rows_all]), np.einsum("ij,ij->i", d_all, e1[rows_all])
    )
    sector = np.minimum(((ang + np.pi) * (SECTORS / (2 * np.pi))).astype(np.int64), SECTORS - 1)
    # neighbours are sorted by distance, so the first of each (row, sector) is the nearest
    cand = np.flatnonzero(ok)
    _, first = np.unique(rows_all[cand] * SECTORS + sector[cand], return_index=True)
    nearest = cand[first]
    nearest = nearest[
        ~_along_a_flat_normal(d_all[nearest], frames, rows_all[nearest], cols_all[nearest], tau)
    ]
    rank = np.cumsum(ok.reshape(n, kk), axis=1) - 1  # rank among the same-sheet ones
    chosen = ok & (rank.ravel() < k)
    chosen[nearest] = True
    r, c = rows_all[chosen], cols_all[chosen]
    w = np.linalg.norm(d_all[chosen], axis=1)
    lo, hi = np.minimum(r, c), np.maximum(r, c)
    key = lo * n + hi
    bad = np.flatnonzero(~ok)
    cut = np.unique(
        np.minimum(rows_all[bad], cols_all[bad]) * n + np.maximum(rows_all[bad], cols_all[bad])
    )
    keep = ~np.isin(key, cut) & (w > 0)
    key, lo, hi, w = key[keep], lo[keep], hi[keep], w[keep]
    _, first = np.unique(key, return_index=True)  # an edge chosen from both ends once
    lo, hi, w = lo[first], hi[first], w[first]
    lo, hi, w = _without_bridges_across(lo, hi, w, frames, k)
    g = sparse.csr_matrix(
        (np.concatenate([w, w]), (np.concatenate([lo, hi]), np.concatenate([hi, lo]))),
        shape=(n, n),
    )
    g.sort_indices()
    return g


def _without_bridges_across(
    lo: np.ndarray, hi: np.ndarray, w: np.ndarray, frames: LocalFrames, k: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The edges (lo, hi, w) less the sector edges from a row without a plane that have no detour.

    At a corner or an edge of a closed box whose wall is about as thick as
    the patch, the 24-neighbour patch holds two faces of the crease and the
    other shell, so the point has no plane (planarity above FLAT_PLANARITY):
    :func:`other_sheet` finds no layers and :func:`_along_a_flat_normal` has
    no normal to judge by, and a sector neighbour there may be straight
    across the wall (hollow box 3 spacings thick, 20k points: 6 graph edges
    between the two shells, each 3.0-3.1 spacings long, a sector neighbour
    of rank 19-23, every one with an end without a plane; they carried all
    902 pairs of L between the shells).  Such an edge is a bridge: along
    the surface its ends are joined by other short paths, across a wall only
    around the rim, or, for two shells, not at all.  So each sector edge
    (longer than both ends' ``k``-th neighbour: no kNN edge) with an end
    without a plane is kept only when the other edges join its ends within
    the kernel's surface test (:func:`connected_mask`: ``KAPPA`` times its
    length plus the slack): first the edges not judged, then those plus the
    judged ones kept so far, until no more are kept.  A bridge is never
    kept (only another bridge could give it its detour); an edge along the
    surface whose detour runs through other judged ones is (plate 3
    spacings thick, 20k points: 118 of 3976 judged edges dropped with the
    first pass alone, none with the rounds; hollow box: the 6 between the
    shells and no other).  Edges between rows with a clear plane are not
    judged here.
    """
    reach_k = frames.distances[:, min(k, frames.distances.shape[1]) - 1]
    flat = frames.planarity < FLAT_PLANARITY
    judged = (w > reach_k[lo]) & (w > reach_k[hi]) & ~(flat[lo] & flat[hi])
    if not judged.any():
        return lo, hi, w
    n = frames.neighbors.shape[0]
    slack = SLACK * float(np.median(w))
    keep = ~judged
    j = np.flatnonzero(judged)
    # the edges kept are detours for the others: a bridge across a wall
    # never gets one (only another bridge could give it), an edge along the
    # surface next to other judged ones often does only through them
    while j.size:
        r, c, x = lo[keep], hi[keep], w[keep]
        g = sparse.csr_matrix(
            (np.concatenate([x, x]), (np.concatenate([r, c]), np.concatenate([c, r]))),
            shape=(n, n),
        )
        g.sort_indices()
        detour = connected_mask(g, np.arange(j.size + 1), hi[j], w[j], sources=lo[j], slack=slack)
        if not detour.any():
            break
        keep[j[detour]] = True
        j = j[~detour]
    return lo[keep], hi[keep], w[keep]


def _along_a_flat_normal(
    d: np.ndarray, frames: LocalFrames, rows: np.ndarray, cols: np.ndarray, tau: np.ndarray
) -> np.ndarray:
    """Pairs whose offset ``d`` runs along the normal of an end that has a clear plane.

    :func:`other_sheet` and :func:`across_wall` ask for parallel normals at
    both ends, but at a crease of a thin-walled box the PCA normal of a point
    on the edge leans to the other face (up to 80 degrees off), and an edge
    straight across the wall gets through; the sector neighbours of
    :func:`sheet_graph` take it where the own face leaves a sector empty
    (hollow box 3 spacings thick, 20k points: 62 graph edges between its two
    shells, all 3.0-3.2 spacings long, each within 22 degrees of the true
    normal of one end).  Such an edge is within ~37 degrees
    (``EDGE_ACROSS_COS``) of the normal of an end whose plane is clear
    (planarity below FLAT_PLANARITY) and longer than its gap ``tau``; along
    a face it is near-tangent, and an edge that leaves a face over a crease
    that steeply starts within 3/4 of its drop from the crease, where the
    24-neighbour plane is not clear.
    """
    length = np.linalg.norm(d, axis=1)
    out = np.zeros(d.shape[0], dtype=np.bool_)
    for end in (rows, cols):
        along = np.abs(np.einsum("ij,ij->i", d, frames.normals[end])) > EDGE_ACROSS_COS * length
        out |= along & (frames.planarity[end] < FLAT_PLANARITY) & (length > tau[end])
    return out


def default_slack(graph: sparse.csr_matrix) -> float:
    return SLACK * float(np.median(graph.data)) if graph.nnz else 0.0


def connected_mask(
    graph: sparse.csr_matrix,
    cand_indptr: np.ndarray,
    cand_indices: np.ndarray,
    cand_dist: np.ndarray,
    *,
    sources: np.ndarray | None = None,
    kappa: float = KAPPA,
    slack: float | None = None,
) -> np.ndarray:
    """For each candidate pair (source i, cand_indices[j]), whether it is surface-connected.

    Parameters
    ----------
    graph : csr_matrix
        :func:`sheet_graph`.
    cand_indptr, cand_indices, cand_dist
        CSR-like candidate lists: row r holds the candidates of point
        ``sources[r]`` (default: row r is point r) and their Euclidean distances.

    Returns
    -------
    ndarray of bool, aligned with ``cand_indices``.
    """
    return connected_distances(
        graph, cand_indptr, cand_indices, cand_dist, sources=sources, kappa=kappa, slack=slack
    )[0]


def connected_distances(
    graph: sparse.csr_matrix,
    cand_indptr: np.ndarray,
    cand_indices: np.ndarray,
    cand_dist: np.ndarray,
    *,
    sources: np.ndarray | None = None,
    kappa: float = KAPPA,
    slack: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`connected_mask`, and the graph distance of every candidate pair.

    The distances are those of the bounded Dijkstra (inf where the candidate
    lies beyond the row's bound ``kappa`` x its farthest candidate + ``slack``).
    """
    s = default_slack(graph) if slack is None else float(slack)
    src = np.arange(cand_indptr.size - 1) if sources is None else np.asarray(sources, np.int64)
    graph_dist = np.full(cand_indices.shape[0], np.inf)
    mask = _connected(
        graph.indptr.astype(np.int64),
        graph.indices.astype(np.int64),
        graph.data.astype(np.float64),
        src.astype(np.int64),
        cand_indptr.astype(np.int64),
        cand_indices.astype(np.int64),
        cand_dist.astype(np.float64),
        float(kappa),
        s,
        4 * numba.get_num_threads(),
        graph_dist,
    )
    return mask, graph_dist


@njit(cache=True)
def _heap_push(hd: np.ndarray, hn: np.ndarray, size: int, d: float, node: int) -> int:
    i = size
    hd[i] = d
    hn[i] = node
    while i > 0:
        parent = (i - 1) // 2
        if hd[parent] > hd[i] or (hd[parent] == hd[i] and hn[parent] > hn[i]):
            hd[parent], hd[i] = hd[i], hd[parent]
            hn[parent], hn[i] = hn[i], hn[parent]
            i = parent
        else:
            break
    return size + 1


@njit(cache=True)
def _heap_room(hd: np.ndarray, hn: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The heap's arrays, doubled when ``size`` fills them (for one more push)."""
    if size < hd.shape[0]:
        return hd, hn
    hd2 = np.empty(2 * hd.shape[0])
    hn2 = np.empty(2 * hd.shape[0], dtype=np.int64)
    hd2[:size] = hd[:size]
    hn2[:size] = hn[:size]
    return hd2, hn2


@njit(cache=True)
def _heap_pop(hd: np.ndarray, hn: np.ndarray, size: int) -> tuple[float, int, int]:
    d = hd[0]
    node = hn[0]
    size -= 1
    hd[0] = hd[size]
    hn[0] = hn[size]
    i = 0
    while True:
        left = 2 * i + 1
        if left >= size:
            break
        best = left
        right = left + 1
        if right < size and (
            hd[right] < hd[left] or (hd[right] == hd[left] and hn[right] < hn[left])
        ):
            best = right
        if hd[best] < hd[i] or (hd[best] == hd[i] and hn[best] < hn[i]):
            hd[best], hd[i] = hd[i], hd[best]
            hn[best], hn[i] = hn[i], hn[best]
            i = best
        else:
            break
    return d, node, size


@njit(cache=True)
def bounded_dijkstra(
    indptr: np.ndarray,
    indices: np.ndarray,
    weights: np.ndarray,
    source: int,
    bound: float,
    dist: np.ndarray,
    touched: np.ndarray,
) -> int:
    """Graph distances from ``source`` up to ``bound``, written into ``dist``.

    ``dist`` must be all-inf on entry; the nodes written are ``touched[:count]``
    (the return value), so the caller resets just those.
    """
    cap = 64
    hd = np.empty(cap)
    hn = np.empty(cap, dtype=np.int64)
    size = 0
    count = 0
    dist[source] = 0.0
    touched[count] = source
    count += 1
    size = _heap_push(hd, hn, size, 0.0, source)
    while size > 0:
        d, u, size = _heap_pop(hd, hn, size)
        if d > dist[u]:
            continue
        for e in range(indptr[u], indptr[u + 1]):
            v = indices[e]
            nd = d + weights[e]
            if nd < dist[v] and nd <= bound:
                if dist[v] == np.inf:
                    if count >= touched.shape[0]:
                        return -1
                    touched[count] = v
                    count += 1
                dist[v] = nd
                hd, hn = _heap_room(hd, hn, size)
                size = _heap_push(hd, hn, size, nd, v)
    return count


@njit(cache=True, parallel=True)
def _connected(
    indptr: np.ndarray,
    indices: np.ndarray,
    weights: np.ndarray,
    sources: np.ndarray,
    cand_indptr: np.ndarray,
    cand_indices: np.ndarray,
    cand_dist: np.ndarray,
    kappa: float,
    slack: float,
    n_chunks: int,
    graph_dist: np.ndarray,
) -> np.ndarray:
    """Row r: Dijkstra from sources[r] bounded by its farthest candidate; see connected_mask.

    Rows are processed in ``n_chunks`` chunks, each with its own dense distance
    array (reset after every row through the touched list); results do not
    depend on the chunking.  ``graph_dist`` (aligned with the candidates)
    receives each candidate's graph distance.
    """
    n = indptr.shape[0] - 1
    rows = sources.shape[0]
    out = np.zeros(cand_indices.shape[0], dtype=np.bool_)
    n_chunks = max(1, min(rows, n_chunks))
    for c in prange(n_chunks):
        dist = np.full(n, np.inf)
        touched = np.empty(n, dtype=np.int64)
        lo = c * rows // n_chunks
        hi = (c + 1) * rows // n_chunks
        for r in range(lo, hi):
            a = cand_indptr[r]
            b = cand_indptr[r + 1]
            if b == a:
                continue
            far = 0.0
            for j in range(a, b):
                if cand_dist[j] > far:
                    far = cand_dist[j]
            count = bounded_dijkstra(
                indptr, indices, weights, sources[r], kappa * far + slack, dist, touched
            )
            for j in range(a, b):
                graph_dist[j] = dist[cand_indices[j]]
                out[j] = graph_dist[j] <= kappa * cand_dist[j] + slack
            for t in range(count):
                dist[touched[t]] = np.inf
    return out


def _refit(points: np.ndarray, frames: LocalFrames, use_nb: np.ndarray) -> LocalFrames:
    """PCA frames of the neighbours in ``use_nb`` (rows with fewer than 5 keep theirs)."""
    cnt = use_nb.sum(axis=1)
    ev, vecs = neighborhood_pca(
        points, frames.neighbors, relative_to=points, weights=use_nb.astype(np.float64)
    )
    use = (cnt >= 5) & (ev[:, 1] > 0)
    normals = np.where(use[:, None], vecs[:, :, 0], frames.normals)
    e2 = np.where(use[:, None], vecs[:, :, 1], frames.e2)
    e1 = np.where(use[:, None], vecs[:, :, 2], frames.e1)
    with np.errstate(invalid="ignore", divide="ignore"):
        planarity = np.where(
            use, ev[:, 0] / np.where(ev[:, 1] > 0, ev[:, 1], 1.0), frames.planarity
        )
    return LocalFrames(
        frames.neighbors,
        frames.distances,
        np.ascontiguousarray(normals),
        np.ascontiguousarray(e1),
        np.ascontiguousarray(e2),
        planarity,
    )


def _layer_planes(
    points: np.ndarray, frames: LocalFrames, rows: np.ndarray, seen: np.ndarray | None = None
) -> LocalFrames:
    """On the ``rows`` (bool) without a clear plane, the plane of the layer that holds the point.

    On a wall about two spacings thick the 24-neighbour patch is a slab of
    two layers, and where the split of :func:`other_sheet` misses the PCA of
    the neighbours kept mixes both: no clear plane (planarity above
    ``FLAT_PLANARITY``), a normal tilted anywhere.  The own layer is the
    plane through the point that holds most neighbours: each normal of the
    point and of its neighbours is a candidate plane, the one with most
    neighbours within the gap (``gap_threshold``) of it wins (ties: the
    smaller sum of squared offsets, then the lower candidate), and its
    inliers are refitted.  Where that plane shows no second layer and half
    the patch or more is ``seen`` (:func:`find_walls`), the candidates that
    show a thin one filling the patch (:func:`_shows_a_layer`) compete
    instead.  A row keeps the new frame only when that plane is
    clear and the rest of its patch is the other face, a parallel layer
    (:func:`_second_layer`); elsewhere nothing changes.  Washer 2 spacings
    thick, 20k points: 8.6 % of the points of its flat faces had a normal
    more than 20 degrees off, 3-4 % after (the rest next to the rim).
    Without that second round a plane tilted through both layers won on
    inliers in the middle of the faces too, the row kept its bad frame and
    graph edges straight across the wall joined the faces there (20k
    points: 56 edges with both ends over 5 spacings from a rim; washer
    5.59 -> 2.43 % mean error on 30 eigenvalues, docs/accuracy.md).
    """
    todo = np.flatnonzero(rows & ~(frames.planarity < FLAT_PLANARITY))
    if todo.size == 0:
        return frames
    nb = frames.neighbors[todo]
    d = points[nb] - points[todo][:, None, :]  # (m, k, 3)
    cand = np.concatenate([frames.normals[todo][:, None, :], frames.normals[nb]], axis=1)
    zs = np.einsum("mkj,mcj->mck", d, cand)  # (m, candidate, neighbour), signed
    z = np.abs(zs)
    tau = gap_threshold(frames.distances)[todo]
    inl = z <= tau[:, None, None]
    count = inl.sum(axis=2)
    sq = np.where(inl, z * z, 0.0).sum(axis=2)
    # a candidate whose off-plane points form no parallel second layer is no
    # face of the wall: a plane tilted through both layers can hold as many
    # inliers as the own layer (washer 2 spacings thick, 20k points: 56 graph
    # edges between the faces more than 5 spacings from a rim, each with an
    # end whose patch had no clear plane).  So where the plane with most
    # inliers shows no layer (the rows the old rule left with a bad frame),
    # those that do compete; a row whose best plane shows one keeps it
    has_layer, clean_layer = _shows_a_layer(frames, nb, cand, zs, tau)
    best = _most_inliers(count, sq)
    pick = np.arange(todo.size)
    retry = ~has_layer[pick, best] & clean_layer.any(axis=1)
    if seen is not None:
        # only amid the points that see the other face (:func:`find_walls`;
        # half the patch at least): the rings around a few seen points are
        # beside a wall's rims and creases (ribbed plate, 20k points, seed
        # 3: 25 points seen, 1189 walled, first 10 eigenvalues 5.4 % off
        # with the retry on all of them); the row itself may be unseen, its
        # frame is what is wrong (washer: 5.58 % with the retry on the seen
        # rows alone)
        retry &= 2 * seen[nb].sum(axis=1) >= nb.shape[1]
    best[retry] = _most_inliers(np.where(clean_layer, count, -1), sq)[retry]
    use = np.zeros(frames.neighbors.shape, dtype=np.bool_)
    use[todo] = inl[pick, best]
    layered = _refit(points, frames, use)
    take = np.zeros(points.shape[0], dtype=np.bool_)
    take[todo] = layered.planarity[todo] < FLAT_PLANARITY
    # and only where the patch holds the other face as a layer: beside a rim
    # or a crease the plane with most inliers is one of its faces, but the
    # point may lie on the other (plate 3 spacings thick, 20k points: area
    # 1.014 -> 1.025 with the layered planes on every such row)
    normal = cand[pick, best]
    par = np.abs(np.einsum("mkj,mj->mk", frames.normals[nb], normal)) > PARALLEL_COS
    take[todo] &= np.isfinite(_second_layer(np.einsum("mkj,mj->mk", d, normal), tau, par))
    return _merge(frames, layered, take)


# the layer preference of :func:`_shows_a_layer` holds for a second layer at
# most this many gaps off (about 2.5 spacings; a wall 2 spacings thick: 3.5)
THIN_LAYER = 4.5


def _shows_a_layer(
    frames: LocalFrames, nb: np.ndarray, cand: np.ndarray, zs: np.ndarray, tau: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per row and candidate normal, whether the patch off that plane is a second layer.

    ``nb`` (m, k) the rows' neighbours, ``cand`` (m, c, 3) the candidate
    normals, ``zs`` (m, c, k) the neighbours' signed offsets from each
    candidate plane, ``tau`` (m,) the gap: :func:`_second_layer` per
    candidate, and the same with nothing off the plane on the other side.
    """
    m, c, k = zs.shape
    par = np.abs(np.einsum("mkj,mcj->mck", frames.normals[nb], cand)) > PARALLEL_COS
    layer = _second_layer(zs.reshape(m * c, k), np.repeat(tau, c), par.reshape(m * c, k))
    layer = layer.reshape(m, c)
    # and nothing off the plane on the other side: a point on a rim face
    # sees, through a plane parallel to the wall, the faces above and below
    # it (plate 3 spacings thick, 20k points: 4.59 % mean error, area 1.020
    # with that plane taken at the rim)
    t = tau[:, None, None]
    opposite = np.where(layer > 0, (zs < -t).sum(axis=2), (zs > t).sum(axis=2))
    # and the two layers are the whole patch but for a few, as in the
    # middle of a slab (beside a rim or a crease the other face's points
    # spread off the plane; a limit, not measured to matter: the ribbed
    # plate of tests/core/test_creases.py needed the seen-patch condition
    # of _layer_planes)
    with np.errstate(invalid="ignore"):
        on_two = (np.abs(zs) <= t).sum(axis=2) + (np.abs(zs - layer[:, :, None]) <= t).sum(axis=2)
    # and only for walls about 2 spacings thick (the offset about 3.5 gaps):
    # a 3-spacing wall has its own clear planes (a limit too, not measured
    # to matter)
    thin = np.abs(layer) <= THIN_LAYER * tau[:, None]
    clean = (opposite < MIN_LAYER) & (on_two > k - MIN_LAYER) & thin
    return np.isfinite(layer), np.isfinite(layer) & clean


def _most_inliers(count: np.ndarray, sq: np.ndarray) -> np.ndarray:
    """Per row, the candidate with most inliers, then the tighter plane (then the lower one)."""
    return np.argmin(np.where(count == count.max(axis=1, keepdims=True), sq, np.inf), axis=1)


def _second_layer(z: np.ndarray, tau: np.ndarray, parallel: np.ndarray) -> np.ndarray:
    """Per row of signed offsets ``z`` from the own plane, the offset of the other face's layer.

    The neighbours off the plane by more than the gap ``tau``, on the side
    that holds most of them, must lie within ``tau`` of their median offset
    with normals ``parallel`` to the plane's (two thirds of them, at least
    ``MIN_LAYER``): the other face of a wall; their median is returned.
    Beside a rim or a crease the points off the plane spread from the plane
    outwards and their normals turn, and the row gets nan.
    """
    above, below = z > tau[:, None], z < -tau[:, None]
    side = np.where((above.sum(axis=1) >= below.sum(axis=1))[:, None], above, below)
    cnt = side.sum(axis=1)
    med = _masked_median(z, side)
    near = side & parallel & (np.abs(z - med[:, None]) <= tau[:, None])
    return np.where((cnt >= MIN_LAYER) & (3 * near.sum(axis=1) >= 2 * cnt), med, np.nan)


def _masked_median(z: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per row, the median of ``z`` where ``mask`` is set (0 where it is nowhere)."""
    cnt = mask.sum(axis=1)
    zs = np.sort(np.where(mask, z, np.inf), axis=1)
    lo = zs[np.arange(z.shape[0]), np.maximum(cnt - 1, 0) // 2]
    hi = zs[np.arange(z.shape[0]), np.maximum(cnt, 1) // 2]
    return np.where(cnt > 0, 0.5 * (lo + hi), 0.0)


def layer_offsets(points: np.ndarray, frames: LocalFrames, rows: np.ndarray) -> np.ndarray:
    """Per point of ``rows`` (bool) with a clear plane, the offset of a second layer, else nan.

    Offsets along ``frames.normals`` (signed): on a wall about two spacings
    thick the neighbours that are not on the point's plane form the other
    face, a parallel layer (:func:`_second_layer`).  Then any point near that
    layer is across the wall (:func:`in_layer`), whatever its own normal:
    next to a rim the normals lean and the two-sided tests of
    :func:`other_sheet` and :func:`across_wall` let such pairs through.
    """
    out = np.full(points.shape[0], np.nan)
    todo = np.flatnonzero(rows & (frames.planarity < FLAT_PLANARITY))
    if todo.size:
        nb = frames.neighbors[todo]
        z = np.einsum("mkj,mj->mk", points[nb] - points[todo][:, None, :], frames.normals[todo])
        par = np.abs(np.einsum("mkj,mj->mk", frames.normals[nb], frames.normals[todo]))
        out[todo] = _second_layer(z, gap_threshold(frames.distances)[todo], par > PARALLEL_COS)
    return out


def in_layer(
    points: np.ndarray,
    frames: LocalFrames,
    layer: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
) -> np.ndarray:
    """Pairs whose ``cols`` end lies in the second layer (:func:`layer_offsets`) of ``rows``."""
    z = np.einsum("ij,ij->i", points[cols] - points[rows], frames.normals[rows])
    tau = gap_threshold(frames.distances)[rows]
    # a point with a clear plane across the row's normal is on a rim or a
    # crease face, not on the other face of the wall
    turned = (frames.planarity[cols] < FLAT_PLANARITY) & (
        np.abs(np.einsum("ij,ij->i", frames.normals[cols], frames.normals[rows])) <= PARALLEL_COS
    )
    with np.errstate(invalid="ignore"):
        return (np.abs(z - layer[rows]) <= tau) & ~turned


@dataclass(frozen=True)
class Sheets:
    """What :func:`same_sheet` found.

    Attributes
    ----------
    frames : LocalFrames
        Same neighbours; on the walled rows, normals, tangents and planarity
        from the PCA of the point's surface-connected neighbours; elsewhere the
        frames given, unchanged.
    valid : ndarray of shape (n, k) of bool
        Which of ``frames.neighbors`` are on the point's own sheet and
        surface-connected to it (all of them outside the walled rows).
    seen : ndarray of shape (n,) of bool
        Points with a neighbour on the opposite face of a wall, or that are
        such a neighbour: where a wall is.
    walled : ndarray of shape (n,) of bool
        ``seen`` and their neighbours: the rows the surface tests ran on.
    graph : csr_matrix or None
        :func:`sheet_graph` (None when no wall was seen).
    at_reach : ndarray of shape (n,) or None
        Per point, the distance to its nearest partner across a wall found
        at the kernel's reach (:func:`walls_at_reach`; inf where none), for
        :func:`wall_thickness`; None before that test ran or found nothing.
    layer : ndarray of shape (n,) or None
        Per point, the offset along its normal of the other face of a wall
        where its patch holds that face as a second layer
        (:func:`layer_offsets`; nan elsewhere), for :func:`in_layer`.
    """

    frames: LocalFrames
    valid: np.ndarray
    seen: np.ndarray
    walled: np.ndarray
    graph: sparse.csr_matrix | None
    at_reach: np.ndarray | None = None
    layer: np.ndarray | None = None

    @property
    def any(self) -> bool:
        return bool(self.walled.any())


def _merge(frames: LocalFrames, new: LocalFrames, rows: np.ndarray) -> LocalFrames:
    """``frames`` with the rows ``rows`` (bool) taken from ``new``."""
    r = rows[:, None]
    return LocalFrames(
        frames.neighbors,
        frames.distances,
        np.ascontiguousarray(np.where(r, new.normals, frames.normals)),
        np.ascontiguousarray(np.where(r, new.e1, frames.e1)),
        np.ascontiguousarray(np.where(r, new.e2, frames.e2)),
        np.where(rows, new.planarity, frames.planarity),
    )


def _small_frames(points: np.ndarray, frames: LocalFrames) -> LocalFrames:
    """Frames from the ``SMALL_PCA`` nearest neighbours (same neighbour lists)."""
    ev, vecs = neighborhood_pca(points, frames.neighbors[:, :SMALL_PCA], relative_to=points)
    with np.errstate(invalid="ignore", divide="ignore"):
        planarity = np.where(ev[:, 1] > 0, ev[:, 0] / ev[:, 1], np.inf)
    return LocalFrames(
        frames.neighbors,
        frames.distances,
        np.ascontiguousarray(vecs[:, :, 0]),
        np.ascontiguousarray(vecs[:, :, 2]),
        np.ascontiguousarray(vecs[:, :, 1]),
        planarity,
    )


def _offset_both_ways(points: np.ndarray, frames: LocalFrames) -> np.ndarray:
    """Pairs (p, q) of the kNN that each lie off the other's plane, shape (n, k) of bool.

    Across a wall both ends see the other one a wall thickness off their
    plane, with parallel normals and a clear plane at each end.  A normal
    tilted by a crease nearby (the 8-neighbour PCA of a point next to a
    cube's edge leans 15-20 degrees) or badly fitted on a small, strongly
    curved tube puts a neighbour off p's plane, but then p lies on q's; and
    a point on the edge itself has no plane (planarity above
    ``FLAT_PLANARITY``).  Measured on a cube, a cylinder and a torus of 8000
    points: 1-2 points left with one such pair, none with two
    (``MIN_ACROSS``).  Cheap (a few products per pair): it is what decides
    where the sheet tests run at all.
    """
    return _offset_both_ways_kernel(
        points,
        frames.neighbors,
        frames.normals,
        frames.planarity,
        gap_threshold(frames.distances),
        SMALL_PCA,
        NOISE_CLEARANCE,
        OPPOSITE_COS,
        FLAT_PLANARITY,
    )


@njit(cache=True, parallel=True)
def _offset_both_ways_kernel(
    points: np.ndarray,
    neighbors: np.ndarray,
    normals: np.ndarray,
    planarity: np.ndarray,
    gap: np.ndarray,
    n_spread: int,
    clearance: float,
    parallel_cos: float,
    flat_planarity: float,
) -> np.ndarray:
    """See :func:`_offset_both_ways`; one pass over the pairs (it runs on every cloud)."""
    n, k = neighbors.shape
    m = min(n_spread, k)
    # per point: the offset it asks of the other face (gap, or clear of its noise)
    tau = np.empty(n)
    for i in prange(n):
        z = np.empty(m)
        for j in range(m):
            q = neighbors[i, j]
            z[j] = abs(
                (points[q, 0] - points[i, 0]) * normals[i, 0]
                + (points[q, 1] - points[i, 1]) * normals[i, 1]
                + (points[q, 2] - points[i, 2]) * normals[i, 2]
            )
        tau[i] = max(gap[i], clearance * np.median(z))
    out = np.zeros((n, k), dtype=np.bool_)
    for i in prange(n):
        if not planarity[i] < flat_planarity:
            continue
        for j in range(k):
            q = neighbors[i, j]
            if not planarity[q] < flat_planarity:
                continue
            d0 = points[q, 0] - points[i, 0]
            d1 = points[q, 1] - points[i, 1]
            d2 = points[q, 2] - points[i, 2]
            par = normals[q, 0] * normals[i, 0] + normals[q, 1] * normals[i, 1]
            par += normals[q, 2] * normals[i, 2]
            if abs(par) <= parallel_cos:
                continue
            fwd = abs(d0 * normals[i, 0] + d1 * normals[i, 1] + d2 * normals[i, 2])
            back = abs(d0 * normals[q, 0] + d1 * normals[q, 1] + d2 * normals[q, 2])
            out[i, j] = fwd > tau[i] and back > tau[q]
    return out


def find_walls(points: np.ndarray, frames: LocalFrames) -> np.ndarray:
    """Points near a wall thinner than the neighbourhood, shape (n,) of bool.

    A point sees a wall when at least ``MIN_ACROSS`` of its neighbours are on
    the other face (:func:`other_sheet`, with normals of the ``SMALL_PCA``
    nearest) and see it off their own plane too (:func:`_offset_both_ways`);
    those neighbours are near the wall as well.  The exact split runs only on
    the rows the cheap test lets through: on a smooth or creased part none.
    """
    small = _small_frames(points, frames)
    both = _offset_both_ways(points, small)
    rows = np.flatnonzero(both.sum(axis=1) >= MIN_ACROSS)
    seen = np.zeros(points.shape[0], dtype=np.bool_)
    if rows.size == 0:
        return seen
    across = both[rows] & other_sheet(
        points,
        small,
        centers=rows,
        neighbors=small.neighbors[rows],
        distances=small.distances[rows],
    )
    across &= (across.sum(axis=1) >= MIN_ACROSS)[:, None]
    seen[rows[across.any(axis=1)]] = True
    seen[small.neighbors[rows][across]] = True
    return seen


def same_sheet(points: np.ndarray, frames: LocalFrames, *, everywhere: bool = False) -> Sheets:
    """Find the walls, then split the neighbourhoods of the points near them.

    The detection (:func:`find_walls`) is cheap and runs everywhere.  On a
    smooth sheet or a crease it finds nothing (sphere, torus, cylinder, cube:
    no point), and the frames, neighbourhoods and therefore the operator are
    exactly those of the plain kNN.  Only the rows near a wall (``walled``: the points that see the
    other face or are seen from it, and their neighbours) pay for the rest:
    on a wall about as thick as the neighbourhood the PCA of all k neighbours
    has no plane to find (measured: washer 2 spacings thick, 24 neighbours,
    mean normal error 29 degrees), so a PCA of the same-face neighbours, the
    split again with the better normals, the surface graph, the bounded
    Dijkstra, and a last PCA of the surface-connected neighbours.
    ``everywhere`` runs all that on every point (walls too thin to be found
    reliably); ``seen`` stays what the detection found.
    """
    n, k = frames.neighbors.shape
    seen = find_walls(points, frames)
    if everywhere:
        walled = np.ones(n, dtype=np.bool_)
    elif not seen.any():
        return Sheets(frames, np.ones((n, k), dtype=np.bool_), seen, seen.copy(), None)
    else:
        walled = seen.copy()
        for _ in range(WALL_RINGS):
            walled[frames.neighbors[walled].ravel()] = True
    rows = np.flatnonzero(walled)
    first = np.zeros((n, k), dtype=np.bool_)
    first[:, : min(SMALL_PCA, k)] = True
    other = other_sheet(points, _refit(points, frames, first)) & walled[:, None]
    own = _merge(frames, _refit(points, frames, ~other), walled)
    # once more with the better normals: the split sharpens
    other = other_sheet(points, own) & walled[:, None]
    own = _merge(frames, _refit(points, frames, ~other), walled)
    layered = _layer_planes(points, own, walled, seen)
    if layered is not own:
        own = layered
        other = other_sheet(points, own) & walled[:, None]
    graph = sheet_graph(points, own, other)
    m = rows.size
    valid = np.ones((n, k), dtype=np.bool_)
    valid[rows] = ~other[rows] & connected_mask(
        graph,
        np.arange(0, m * k + 1, k),
        frames.neighbors[rows].ravel(),
        frames.distances[rows].ravel(),
        sources=rows,
    ).reshape(m, k)
    refit = _merge(frames, _refit(points, frames, valid), walled)
    final = _layer_planes(points, refit, walled, seen)
    valid[rows] &= ~other_sheet(points, final)[rows]
    refit = _merge(frames, _refit(points, frames, valid), walled)
    final = _layer_planes(points, refit, walled, seen)
    layer = layer_offsets(points, final, walled)
    valid[rows] &= ~_in_a_layer(points, final, layer)[rows]
    return Sheets(final, valid, seen, walled, graph, layer=layer)


def _in_a_layer(points: np.ndarray, frames: LocalFrames, layer: np.ndarray) -> np.ndarray:
    """kNN pairs (n, k) of which either end lies in the other's second layer (:func:`in_layer`)."""
    n, k = frames.neighbors.shape
    rows, cols = np.repeat(np.arange(n), k), frames.neighbors.ravel()
    out = in_layer(points, frames, layer, rows, cols) | in_layer(points, frames, layer, cols, rows)
    return out.reshape(n, k)


def restrict_to_sheet(
    d2: sparse.csr_matrix, sheets: Sheets, points: np.ndarray
) -> sparse.csr_matrix:
    """The squared-distance pattern ``d2`` without pairs across a wall or not surface-connected.

    Only rows that reach a point near a wall (``sheets.seen``) are tested; the
    others are returned as they are.
    """
    if sheets.graph is None:
        return d2
    n = d2.shape[0]
    pattern = sparse.csr_matrix((np.ones(d2.nnz), d2.indices, d2.indptr), shape=d2.shape)
    test = sheets.walled | (pattern @ sheets.seen.astype(np.float64) > 0)
    rows = np.repeat(np.arange(n), np.diff(d2.indptr))
    in_test = test[rows]
    sel = np.flatnonzero(test)
    counts = np.diff(d2.indptr)[sel]
    sub_indptr = np.concatenate([[0], np.cumsum(counts)])
    keep = np.ones(d2.nnz, dtype=np.bool_)
    conn, graph_dist = connected_distances(
        sheets.graph, sub_indptr, d2.indices[in_test], np.sqrt(d2.data[in_test]), sources=sel
    )
    frames = sheets.frames
    tau = gap_threshold(frames.distances)
    r, c = rows[in_test], d2.indices[in_test]
    for a, b in ((r, c), (c, r)):
        conn &= ~across_wall(points, frames.normals, frames.planarity, a, b, tau[a])
        if sheets.layer is not None:
            conn &= ~in_layer(points, frames, sheets.layer, a, b)
    keep[in_test] = conn
    keep = _both_ways(keep, rows, d2.indices, n)
    data = d2.data.copy()
    data[in_test] = _around_a_detour(data[in_test], graph_dist)
    out = sparse.csr_matrix((data[keep], (rows[keep], d2.indices[keep])), shape=d2.shape)
    out.sort_indices()
    return out


# on one face of a random sampling the surface graph runs at most this much
# longer than the straight line for 99 % of the kernel's pairs (washer 2
# spacings thick, 20k points, pairs on one flat face: median 1.02, 90 % 1.11,
# 99 % 1.28); a pair whose graph path is longer goes around a rim or a fold
DETOUR = 1.3


def _around_a_detour(d2: np.ndarray, graph_dist: np.ndarray) -> np.ndarray:
    """Squared kernel distances, lengthened to ``graph_dist / DETOUR`` where that is longer.

    The surface test keeps a pair whose graph path is up to ``KAPPA`` times
    the straight line (a 90 degree crease), but the Gaussian takes the
    straight line: two points on the two faces of a wall two spacings thick,
    each a spacing from the rim, are 2 spacings apart in 3-D and 4 along the
    surface.  The graph distance over the typical detour of a flat face is a
    lower estimate of the surface distance there; on one face it is below the
    straight line for 99 % of the pairs and changes nothing.
    """
    longer = np.square(graph_dist / DETOUR)
    return np.where(np.isfinite(longer) & (longer > d2), longer, d2)


def _both_ways(keep: np.ndarray, rows: np.ndarray, cols: np.ndarray, n: int) -> np.ndarray:
    """``keep`` less the pairs whose reverse (cols, rows) it drops.

    A row that reaches no point near a wall is not tested and keeps all its
    pairs, and the symmetrised weights would keep half of a pair its other
    end dropped (hollow box 3 spacings thick, 20k points: one pair of L
    between the shells, 3.9 spacings long at a corner, and a second
    eigenvalue of 0.004 where the shells give 0).
    """
    key = rows * n + cols
    dropped = key[~keep]
    if dropped.size == 0:
        return keep
    return keep & ~np.isin(cols * n + rows, dropped)


def wall_thickness(
    points: np.ndarray, sheets: Sheets, quantile: float = 0.05, *, among_seen: bool = True
) -> tuple[float, float]:
    """Thinnest wall the operator treats, and the fraction of points that see one.

    Per point, the distance to the nearest neighbour that :func:`across_wall`
    puts on the opposite face (parallel plane, offset along the normal), both
    ends among the points where a wall was found (``sheets.seen``), or to the
    nearest partner across a wall found at the kernel's reach
    (``sheets.at_reach``), is the local wall thickness; the ``quantile`` over
    the points that have one is the cloud's thinnest wall (robust to a few
    stray pairs).  Pairs between points where no wall was found do not count
    unless ``among_seen`` is False: next to a crease the 24-neighbour normals
    of both ends tilt alike and fake an offset (abc4.stl, 20k points, no two
    parallel faces closer than 0.1 of its size: 1.2 % of the points had such
    a pair, their true offset 0.2 spacings at the median, and reported a wall
    of 1.3 spacings).  (inf, fraction) when under 1 % of the points see one.
    """
    frames = sheets.frames
    n, k = frames.neighbors.shape
    tau = gap_threshold(frames.distances)
    rows = np.repeat(np.arange(n), k)
    cols = frames.neighbors.ravel()
    cut = across_wall(points, frames.normals, frames.planarity, rows, cols, np.repeat(tau, k))
    if among_seen:
        cut &= sheets.seen[rows] & sheets.seen[cols]
    local = np.where(cut.reshape(n, k), frames.distances, np.inf).min(axis=1)
    if sheets.at_reach is not None:
        local = np.minimum(local, sheets.at_reach)
    seen = np.isfinite(local)
    frac = float(seen.mean())
    if frac < 0.01:
        return float("inf"), frac
    return float(np.quantile(local[seen], quantile)), frac


# at the kernel's reach a pair is across a wall only when it runs mostly along
# both normals: on a smooth sheet a pair at distance d is offset by d^2 / 2R
# while the normals turn by d / R, so parallel normals (OPPOSITE_COS) come with
# offsets under a sixth of d; across a wall the offset is the thickness, more
# than half the kernel radius (2 sigma = 4 spacings) for walls the kNN misses
REACH_COS = 0.5


def walls_at_reach(points: np.ndarray, sheets: Sheets, d2: sparse.csr_matrix) -> Sheets:
    """``sheets`` with the walls that only the kernel's neighbourhood ``d2`` reaches across.

    A wall 3.5-4 spacings thick has no point of its other face among the 24
    nearest, so :func:`find_walls` does not see it, but the Gaussian (radius
    4 spacings) couples the two faces (ribbed plate, sheet bracket).  The same
    two-sided test on the kernel's pairs: parallel normals, each end off the
    other's plane by the gap and clear of its own noise, mostly along the
    normals (``REACH_COS``), two such pairs per point and two of its partners
    found alike.  The points found join
    ``seen`` (the kernel restriction of :func:`restrict_to_sheet` then runs on
    the rows that reach them) and get the surface graph; their frames and
    areas are kept, and their distances across (``at_reach``) go into the
    thickness :func:`wall_thickness` reports.  When nothing new is found
    ``sheets`` is returned as it is.
    """
    frames = sheets.frames
    across = _across_at_reach_kernel(
        points,
        d2.indptr,
        d2.indices,
        frames.normals,
        frames.planarity,
        _noise_clearance(points, frames, gap_threshold(frames.distances)),
        OPPOSITE_COS,
        FLAT_PLANARITY,
        REACH_COS,
    )
    found = _row_count(across, d2.indptr) >= MIN_ACROSS
    # and two of its partners see a wall as well: a wall is a sheet of such
    # points, a noise tail a lone one (noisy cube of seed 1, 10k points, noise
    # 0.4 spacings, with the noise measured on 8-neighbour planes: one point
    # with two pairs, none confirmed; ribbed plate 20k: 2593 of 3000
    # confirmed, sheet bracket 14344 of 14472)
    found &= _row_count(across & found[d2.indices], d2.indptr) >= MIN_ACROSS
    if not (found & ~sheets.seen).any():
        return sheets
    n = points.shape[0]
    rows = np.repeat(np.arange(n), np.diff(d2.indptr))
    pair = across & found[rows] & found[d2.indices]
    at_reach = np.full(n, np.inf)
    np.minimum.at(at_reach, rows[pair], np.sqrt(d2.data[pair]))
    seen = sheets.seen | found
    graph = sheets.graph
    if graph is None:
        k = frames.neighbors.shape[1]
        graph = sheet_graph(points, frames, np.zeros((n, k), dtype=np.bool_))
    return Sheets(
        frames, sheets.valid, seen, sheets.walled | found, graph, at_reach, layer=sheets.layer
    )


def _row_count(flags: np.ndarray, indptr: np.ndarray) -> np.ndarray:
    """Per CSR row, how many of its entries ``flags`` sets."""
    c = np.concatenate([[0], np.cumsum(flags, dtype=np.int64)])
    return c[indptr[1:]] - c[indptr[:-1]]


def _noise_clearance(points: np.ndarray, frames: LocalFrames, gap: np.ndarray) -> np.ndarray:
    """Per point the offset it asks of the other face: the gap, or clear of its noise.

    The noise is the median offset of the ``SMALL_PCA`` nearest from the
    plane of ``frames`` (the 24-neighbour one where the kNN saw no wall: it
    fits the noise less than the 8-neighbour plane of :func:`find_walls`, so
    it asks a little more, and costs no second PCA).
    """
    nb = frames.neighbors[:, :SMALL_PCA]
    z = np.abs(np.einsum("nkj,nj->nk", points[nb] - points[:, None, :], frames.normals))
    return np.maximum(gap, NOISE_CLEARANCE * np.median(z, axis=1))


@njit(cache=True, parallel=True)
def _across_at_reach_kernel(
    points: np.ndarray,
    indptr: np.ndarray,
    indices: np.ndarray,
    normals: np.ndarray,
    planarity: np.ndarray,
    tau: np.ndarray,
    parallel_cos: float,
    flat_planarity: float,
    reach_cos: float,
) -> np.ndarray:
    """See :func:`walls_at_reach`; one pass over the kernel's pairs."""
    n = indptr.size - 1
    out = np.zeros(indices.size, dtype=np.bool_)
    for i in prange(n):
        if not planarity[i] < flat_planarity:
            continue
        for e in range(indptr[i], indptr[i + 1]):
            q = indices[e]
            if not planarity[q] < flat_planarity:
                continue
            par = normals[q, 0] * normals[i, 0] + normals[q, 1] * normals[i, 1]
            par += normals[q, 2] * normals[i, 2]
            if abs(par) <= parallel_cos:
                continue
            d0 = points[q, 0] - points[i, 0]
            d1 = points[q, 1] - points[i, 1]
            d2 = points[q, 2] - points[i, 2]
            dist = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            fwd = abs(d0 * normals[i, 0] + d1 * normals[i, 1] + d2 * normals[i, 2])
            back = abs(d0 * normals[q, 0] + d1 * normals[q, 1] + d2 * normals[q, 2])
            out[e] = (
                fwd > tau[i]
                and back > tau[q]
                and fwd > reach_cos * dist
                and back > reach_cos * dist
            )
    return out


def surface_balls(
    graph: sparse.csr_matrix,
    points: np.ndarray,
    sources: np.ndarray,
    radius: float,
    *,
    kappa: float = KAPPA,
    slack: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per source, the points within ``radius`` (straight line) that are surface-connected.

    The same test as :func:`connected_mask` (graph distance at most ``kappa``
    times the straight one plus ``slack``), but from each source's bounded
    Dijkstra outwards instead of on given candidates: the reduced basis takes
    its supports this way on a cloud with thin walls (a ball in 3-D holds both
    faces of a wall).  Returns CSR-like ``(indptr, indices, distances)``, row r
    for ``sources[r]``, each row in the order Dijkstra reached its points
    (deterministic: ties by index), the straight-line distances.
    """
    s = default_slack(graph) if slack is None else float(slack)
    g = sparse.csr_matrix(graph)
    args = (
        g.indptr.astype(np.int64),
        g.indices.astype(np.int64),
        g.data.astype(np.float64),
        np.ascontiguousarray(points, dtype=np.float64),
        np.asarray(sources, dtype=np.int64),
        float(radius),
        float(kappa),
        s,
        4 * numba.get_num_threads(),
    )
    counts = _surface_balls(*args, np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    indices = np.empty(indptr[-1], dtype=np.int64)
    dist = np.empty(indptr[-1])
    _surface_balls(*args, indptr, indices, dist)
    return indptr, indices, dist


@njit(cache=True, parallel=True)
def _surface_balls(
    indptr: np.ndarray,
    indices: np.ndarray,
    weights: np.ndarray,
    points: np.ndarray,
    sources: np.ndarray,
    radius: float,
    kappa: float,
    slack: float,
    n_chunks: int,
    out_indptr: np.ndarray,
    out_indices: np.ndarray,
    out_dist: np.ndarray,
) -> np.ndarray:
    """Counts per source (``out_indptr`` empty), or fills the rows (``out_indptr`` given)."""
    n = indptr.shape[0] - 1
    rows = sources.shape[0]
    counts = np.zeros(rows, dtype=np.int64)
    fill = out_indptr.shape[0] > 0
    n_chunks = max(1, min(rows, n_chunks))
    for c in prange(n_chunks):
        dist = np.full(n, np.inf)
        touched = np.empty(n, dtype=np.int64)
        lo = c * rows // n_chunks
        hi = (c + 1) * rows // n_chunks
        for r in range(lo, hi):
            src = sources[r]
            count = bounded_dijkstra(
                indptr, indices, weights, src, kappa * radius + slack, dist, touched
            )
            k = 0
            for t in range(count):
                v = touched[t]
                d0 = points[v, 0] - points[src, 0]
                d1 = points[v, 1] - points[src, 1]
                d2 = points[v, 2] - points[src, 2]
                e = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
                if e < radius and dist[v] <= kappa * e + slack:
                    if fill:
                        out_indices[out_indptr[r] + k] = v
                        out_dist[out_indptr[r] + k] = e
                    k += 1
                dist[v] = np.inf
            counts[r] = k
    return counts
