"""Local descriptors at persistent maxima, correspondences and partial matching.

In the spirit of Dey, Li, Luo, Wang, Wang & Wang (2010), "Persistent heat
signature for pose-oblivious matching of incomplete models": the feature
points of a cloud are the maxima of its HKS that are persistent (0-dim
persistence of superlevel sets, :mod:`hks.persistence`) and that persist over
a range of scales; each is described by its multi-scale HKS.  A partial scan
keeps the features of the part it shows, so the *directed* distance from its
features to their nearest features on the complete model is small when the
scan is a piece of that model, whatever the rest of the model looks like.

What the worker stores per cloud is a :class:`FeatureSet`: the feature points
and the rows of the eigenvector matrix at them (``m x k``, a few kB).  From
that, the HKS of the features at *any* time is one small matrix product, so a
pair of clouds is compared on a time grid common to both (the smallest time
resolved by both spectra up to the larger of the two smallest non-zero
eigenvalues' times) without touching the per-point arrays.

Normalisation of the local descriptor (``normalize``):

``"heat_trace"``
    ``log(h_t(x) / Z(t))``, Sun et al.'s scaling.  At small t
    ``Z(t) ~ A / (4 pi t)``, so it subtracts ``log A``: two complete copies of
    a part agree, but a partial scan with 70 % of the area is shifted by
    ``log 0.7`` at every scale.
``"local"`` (default)
    ``log(4 pi t h_t(x))``: the same as heat-trace normalisation times the
    area at small t, but with no global quantity in it, so a piece and the
    whole agree where the heat has not yet reached the missing part.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import expm_multiply
from scipy.spatial import cKDTree

from .errors import HKSError
from .laplacian import LaplacianOperator, estimate_operator
from .neighbors import local_frames
from .persistence import smooth_on_graph, symmetric_graph, track_maxima
from .signature import LN10x4

if TYPE_CHECKING:
    from .pipeline import AnalysisResult

# small times live on a fixed absolute grid t = 2**(j/4) shared by every cloud, so
# that any two feature sets can be compared on the exponents both resolve
SMALL_T_STEPS_PER_OCTAVE = 4
# resolved small times, in units of the operator's kernel time (below ~4 the
# heat kernel is the Gaussian of the operator itself) ...
SMALL_T_MIN_KERNEL_TIMES = 4.0
SMALL_T_MAX_KERNEL_TIMES = 64.0
# ... and of the area: above A/150 heat reaches across a typical part
SMALL_T_MAX_AREA_FRACTION = 1.0 / 150.0

LocalNormalization = Literal["local", "heat_trace"]
Scales = Literal["small", "spectral", "both"]


@dataclass(frozen=True)
class FeatureSet:
    """Feature points of one cloud and what is needed to describe them at any time.

    Attributes
    ----------
    points : ndarray of shape (m,), int64
        Point indices of the features, most significant first.
    xyz : ndarray of shape (m, 3)
        Their coordinates (in the analysed cloud's frame).
    persistence : ndarray of shape (m,)
        Best relative persistence along the feature's track (``inf`` for a
        global maximum).
    scale_range : ndarray of shape (m, 2)
        First and last time (not index) over which the feature persists.
    rows : ndarray of shape (m, k)
        Eigenvector rows at the features.
    eigenvalues : ndarray of shape (k,)
    area : float
    small_t_exponents : ndarray of shape (g,), int64
        The small times ``t = 2 ** (j / 4)`` at which ``small_t`` is given.
    small_t : ndarray of shape (m, g)
        ``log(4 pi t h_t(x))`` at those times, computed exactly by heat
        diffusion (no eigenpair truncation), see :func:`small_time_signature`.
    near_boundary : ndarray of shape (m,), bool
        The feature lies within reach of the small-time heat of an open
        boundary of the scan (a cut, an occlusion): its descriptor describes the
        cut, not the part, and partial matching ignores it.
    """

    points: np.ndarray
    xyz: np.ndarray
    persistence: np.ndarray
    scale_range: np.ndarray
    rows: np.ndarray
    eigenvalues: np.ndarray
    area: float
    small_t_exponents: np.ndarray
    small_t: np.ndarray
    near_boundary: np.ndarray

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def t_resolved(self) -> float:
        """The smallest time the spectrum resolves: ``4 ln10 / lambda_k``."""
        return LN10x4 / float(self.eigenvalues.max())

    @property
    def t_global(self) -> float:
        """``4 ln10 / lambda_1``: past it the HKS is nearly constant."""
        pos = self.eigenvalues[self.eigenvalues > 0]
        return LN10x4 / float(pos.min()) if pos.size else self.t_resolved

    def hks(self, times: np.ndarray) -> np.ndarray:
        """HKS of the features.

        Returns
        -------
        ndarray of shape (m, n_times)
        """
        t = np.asarray(times, dtype=np.float64).ravel()
        return (self.rows * self.rows) @ np.exp(-np.outer(self.eigenvalues, t))


def boundary_points(points: np.ndarray, *, n_neighbors: int = 24,
                    max_gap: float = 0.6 * math.pi) -> np.ndarray:
    """Points on an open boundary of the sampled surface (a scan's edge).

    A point is on the boundary when its neighbours, projected onto its PCA
    tangent plane, leave an angular gap wider than ``max_gap``: inside a
    surface, even at a sharp edge or corner of a part, they surround it.  With
    random sampling about 24 neighbours are needed (with 12, half the points of
    a cube showed a right-angle gap somewhere); the few isolated false
    positives left are why callers count boundary points rather than test one.

    Parameters
    ----------
    points : ndarray of shape (n, 3)
    n_neighbors : int
    max_gap : float
        Radians.

    Returns
    -------
    ndarray of shape (n,), bool
    """
    pts = np.asarray(points, dtype=np.float64)
    nb = local_frames(pts, min(int(n_neighbors), pts.shape[0] - 1)).neighbors
    d = pts[nb] - pts[:, None, :]
    centred = d - d.mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))
    u = np.einsum("nkj,nj->nk", d, vecs[:, :, 2])
    v = np.einsum("nkj,nj->nk", d, vecs[:, :, 1])
    ang = np.sort(np.arctan2(v, u), axis=1)
    gaps = np.diff(np.concatenate([ang, ang[:, :1] + 2.0 * math.pi], axis=1), axis=1)
    return np.asarray(gaps.max(axis=1) > max_gap)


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
    return np.arange(math.ceil(q * math.log2(lo)), math.floor(q * math.log2(hi)) + 1,
                     dtype=np.int64)


def small_time_signature(L: sparse.spmatrix, mass: np.ndarray, centers: np.ndarray,
                         times: np.ndarray, *, points: np.ndarray | None = None) -> np.ndarray:
    """Exact HKS at small times by heat diffusion from each centre.

    ``h_t(x) = [exp(-t S)]_xx / m_x`` with ``S = M^-1/2 L M^-1/2``, applied to
    the indicator columns of the centres with ``expm_multiply``: no eigenpair
    truncation, so scales far below ``4 ln10 / lambda_k`` (where the spectral
    HKS only shows the band limit) are resolved.  With ``points`` the diffusion
    runs on the points within ``8 sqrt(t_max)`` of a centre (the heat beyond is
    below 1e-6), which bounds the cost on large clouds.

    Parameters
    ----------
    L : sparse matrix of shape (n, n)
    mass : ndarray of shape (n,)
    centers : ndarray of shape (m,), int
    times : ndarray of shape (g,)
        Ascending, positive.
    points : ndarray of shape (n, 3), optional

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
    d = 1.0 / np.sqrt(m[sub])
    Lc = sparse.csr_matrix(L)[sub][:, sub]
    S = (sparse.diags(d) @ Lc @ sparse.diags(d)).tocsr()
    X = np.zeros((sub.shape[0], c.shape[0]))
    X[pos, np.arange(c.shape[0])] = 1.0
    out = np.empty((c.shape[0], t.shape[0]))
    prev = 0.0
    for k, tk in enumerate(t):  # march from one time to the next
        X = expm_multiply(-(tk - prev) * S, X)
        prev = tk
        h = X[pos, np.arange(c.shape[0])] / m[c]
        out[:, k] = np.log(np.maximum(4.0 * math.pi * tk * h, np.finfo(np.float64).tiny))
    return out


def feature_set(eigenvalues: np.ndarray, eigenvectors: np.ndarray, mass: np.ndarray,
                neighbors: np.ndarray | sparse.spmatrix, points: np.ndarray, *,
                operator: LaplacianOperator | None = None, n_scales: int = 16,
                min_persistence: float = 0.03, smoothing_steps: int = 1,
                max_features: int = 64) -> FeatureSet:
    """Persistent, multi-scale HKS maxima of a cloud (the worker computes this once).

    Maxima are tracked (:func:`hks.persistence.track_maxima`) over ``n_scales``
    log-spaced times between ``4 ln10 / lambda_k`` and ``4 ln10 / lambda_1`` on
    the HKS smoothed by ``smoothing_steps`` area-weighted neighbourhood
    averages; each track gives one feature, at the point where it was most
    persistent.  Tracks are ranked by how many scales they span, then by their
    best persistence.

    Parameters
    ----------
    eigenvalues : ndarray of shape (k,)
    eigenvectors : ndarray of shape (n, k)
    mass : ndarray of shape (n,)
    neighbors : ndarray of shape (n, kk) or sparse matrix
        kNN graph (symmetrised here).
    points : ndarray of shape (n, 3)
    operator : LaplacianOperator, optional
        The operator the spectrum came from, for the exact small-time HKS of
        the features; rebuilt from ``points`` with the default parameters when
        omitted (pass it to avoid the rebuild).
    n_scales : int
    min_persistence : float
        Relative persistence (fraction of each scale's value range) a maximum
        needs at a scale to count there.
    smoothing_steps : int
    max_features : int

    Returns
    -------
    FeatureSet
    """
    lam = np.asarray(eigenvalues, dtype=np.float64)
    phi = np.asarray(eigenvectors, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    if phi.shape != (pts.shape[0], lam.shape[0]):
        raise HKSError("eigenvectors must have shape (n, k) matching points and eigenvalues")
    pos = lam[lam > 0]
    if pos.size < 2:
        raise HKSError("feature extraction needs at least two non-zero eigenvalues")
    times = np.geomspace(LN10x4 / pos.max(), LN10x4 / pos.min(), int(n_scales))
    H = (phi * phi) @ np.exp(-np.outer(lam, times))
    g = symmetric_graph(neighbors)
    Hs = smooth_on_graph(H, g, steps=smoothing_steps, weights=np.asarray(mass, dtype=np.float64))
    tracks = track_maxima(Hs, g, min_persistence=min_persistence)
    chosen: list[int] = []
    pers: list[float] = []
    ranges: list[tuple[float, float]] = []
    for tr in tracks:  # already ranked by length, then persistence
        x = tr.point
        if x in chosen:
            continue
        chosen.append(x)
        pers.append(float(np.max(tr.persistence)))
        ranges.append((float(times[tr.first_scale]), float(times[tr.last_scale])))
        if len(chosen) >= max_features:
            break
    idx = np.asarray(chosen, dtype=np.int64)
    op = operator if operator is not None else estimate_operator(pts)
    area = float(np.sum(mass))
    expo = small_time_grid(op.t, area)
    small = small_time_signature(op.L, np.asarray(op.M.diagonal()), idx,
                                 np.exp2(expo / SMALL_T_STEPS_PER_OCTAVE), points=pts)
    near = np.zeros(idx.shape[0], dtype=bool)
    bnd = np.flatnonzero(boundary_points(pts)) if idx.size else np.zeros(0, dtype=np.int64)
    if bnd.size:
        # within one diffusion length sqrt(4 t) of the largest small time, and
        # at least 3 boundary points there (single ones are sampling gaps)
        t_top = np.exp2(expo[-1] / SMALL_T_STEPS_PER_OCTAVE) if expo.size else op.t
        counts = cKDTree(pts[bnd]).query_ball_point(pts[idx], r=2.0 * math.sqrt(t_top),
                                                    return_length=True)
        near = np.asarray(counts) >= 3
    return FeatureSet(points=idx, xyz=pts[idx], persistence=np.asarray(pers, dtype=np.float64),
                      scale_range=np.asarray(ranges, dtype=np.float64).reshape(-1, 2),
                      rows=phi[idx].copy(), eigenvalues=lam.copy(), area=area,
                      small_t_exponents=expo, small_t=small, near_boundary=near)


def features_of(result: AnalysisResult, *, operator: LaplacianOperator | None = None,
                **kwargs: int | float) -> FeatureSet:
    """:func:`feature_set` of an :class:`hks.AnalysisResult`.

    Without ``operator`` the Laplacian is rebuilt with the result's method and
    heat time (``AnalysisResult`` does not keep it).
    """
    op = operator
    if op is None:
        diag = result.diagnostics
        op = estimate_operator(result.cloud.points, method=diag.get("method", "spcl"),
                               t=diag.get("t"))
    return feature_set(result.eigenvalues, result.eigenvectors, result.mass, result.neighbors,
                       result.cloud.points, operator=op, **kwargs)  # type: ignore[arg-type]


def common_times(a: FeatureSet, b: FeatureSet, *, n_times: int = 8,
                 span: float = 0.5) -> np.ndarray:
    """A log-spaced time grid both spectra resolve.

    From the larger of the two ``t_resolved`` up to a fraction ``span`` (in log
    scale) of the way to the smaller ``t_global``: the small times see local
    geometry, which a partial scan shares with its complete model; the largest
    ones see the whole part, which it does not.

    Returns
    -------
    times : ndarray of shape (n_times,)
    """
    lo = max(a.t_resolved, b.t_resolved)
    top = min(a.t_global, b.t_global)
    if not 0 < span <= 1:
        raise HKSError("span must be in (0, 1]", span=span)
    hi = lo * (top / lo) ** span if top > lo else 2.0 * lo
    return np.geomspace(lo, max(hi, lo * 1.5), int(n_times))


def local_descriptors(features: FeatureSet, times: np.ndarray, *,
                      normalize: LocalNormalization = "local") -> np.ndarray:
    """Multi-scale log HKS of each feature (see the module docstring for ``normalize``).

    Returns
    -------
    ndarray of shape (m, n_times)
    """
    t = np.asarray(times, dtype=np.float64).ravel()
    h = features.hks(t)
    tiny = np.finfo(np.float64).tiny
    if normalize == "local":
        return np.log(np.maximum(h * (4.0 * math.pi * t)[None, :], tiny))
    if normalize == "heat_trace":
        z = np.exp(-np.outer(features.eigenvalues, t)).sum(axis=0)
        return np.log(np.maximum(h / z[None, :], tiny))
    raise HKSError(f"unknown normalize {normalize!r}; use local or heat_trace")


def descriptor_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """RMS difference (over times) of every pair of local descriptors.

    Returns
    -------
    ndarray of shape (m_a, m_b)
    """
    A = np.asarray(a, dtype=np.float64)
    B = np.asarray(b, dtype=np.float64)
    d2 = ((A[:, None, :] - B[None, :, :]) ** 2).mean(axis=2)
    return np.sqrt(d2)


def pair_descriptors(a: FeatureSet, b: FeatureSet, *, scales: Scales = "small",
                     normalize: LocalNormalization = "local",
                     times: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Local descriptors of two feature sets on the scales both resolve.

    ``scales="small"`` uses the exact small-time HKS on the exponents both
    clouds resolve; ``"spectral"`` the spectral HKS on ``times`` (default
    :func:`common_times`); ``"both"`` concatenates them.  When the two clouds
    share no small time (very different sampling), ``"small"`` falls back to
    ``"spectral"``.

    Returns
    -------
    da : ndarray of shape (m_a, d)
    db : ndarray of shape (m_b, d)
    """
    if scales not in ("small", "spectral", "both"):
        raise HKSError(f"unknown scales {scales!r}; use small, spectral or both")
    blocks_a: list[np.ndarray] = []
    blocks_b: list[np.ndarray] = []
    if scales in ("small", "both"):
        common, ia, ib = np.intersect1d(a.small_t_exponents, b.small_t_exponents,
                                        assume_unique=True, return_indices=True)
        if common.size:
            blocks_a.append(a.small_t[:, ia])
            blocks_b.append(b.small_t[:, ib])
    if scales in ("spectral", "both") or not blocks_a:
        t = common_times(a, b) if times is None else np.asarray(times, dtype=np.float64)
        blocks_a.append(local_descriptors(a, t, normalize=normalize))
        blocks_b.append(local_descriptors(b, t, normalize=normalize))
    return np.hstack(blocks_a), np.hstack(blocks_b)


@dataclass(frozen=True)
class Correspondences:
    """Matched feature points of two clouds.

    Attributes
    ----------
    a_index, b_index : ndarray of shape (c,), int64
        Point indices in cloud a and cloud b.
    score : ndarray of shape (c,)
        ``exp(-d / score_scale)`` of the descriptor distance ``d``, in (0, 1].
    distance : ndarray of shape (c,)
        The descriptor distances.
    """

    a_index: np.ndarray
    b_index: np.ndarray
    score: np.ndarray
    distance: np.ndarray

    def __len__(self) -> int:
        return int(self.a_index.shape[0])


def match_features(a: FeatureSet, b: FeatureSet, *, scales: Scales = "both",
                   times: np.ndarray | None = None,
                   normalize: LocalNormalization = "local", mutual: bool = True,
                   max_distance: float | None = None, score_scale: float = 0.1
                   ) -> Correspondences:
    """Correspondences between the feature points of two clouds.

    Each feature of ``a`` is paired with its nearest feature of ``b`` in
    descriptor space; with ``mutual`` only pairs that are each other's nearest
    are kept (one-to-one, and robust to features that exist on one side only,
    as on a partial scan).

    Parameters
    ----------
    a, b : FeatureSet
    scales : {"both", "small", "spectral"}
        Which descriptor (see :func:`pair_descriptors`); ``"both"`` adds the
        larger spectral scales, which tell apart features that look alike
        locally (the corners of a box of different edge lengths).
    times : ndarray, optional
        Spectral times; defaults to :func:`common_times`.
    normalize : {"local", "heat_trace"}
    mutual : bool
    max_distance : float, optional
        Drop pairs farther apart than this in descriptor space.
    score_scale : float
        Descriptor distance at which the score is ``1/e`` (log-HKS units).

    Returns
    -------
    Correspondences
        Sorted by decreasing score, then by ``a_index``.
    """
    if len(a) == 0 or len(b) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return Correspondences(empty, empty.copy(), np.zeros(0), np.zeros(0))
    D = descriptor_distances(*pair_descriptors(a, b, scales=scales, normalize=normalize,
                                               times=times))
    j = np.argmin(D, axis=1)  # first minimum: deterministic ties
    i = np.arange(D.shape[0])
    keep = np.ones(i.shape[0], dtype=bool)
    if mutual:
        keep &= np.argmin(D, axis=0)[j] == i
    d = D[i, j]
    if max_distance is not None:
        keep &= d <= max_distance
    i, j, d = i[keep], j[keep], d[keep]
    score = np.exp(-d / score_scale)
    order = np.lexsort((a.points[i], -score))
    return Correspondences(a_index=a.points[i][order], b_index=b.points[j][order],
                           score=score[order], distance=d[order])


def partial_distance(partial: FeatureSet, full: FeatureSet, *, scales: Scales = "small",
                     times: np.ndarray | None = None, normalize: LocalNormalization = "local",
                     trim: float = 0.75) -> float:
    """Directed distance from a (possibly partial) scan to a complete model.

    The mean, over the partial's features, of the distance to the nearest
    feature of the full model, after dropping the worst ``1 - trim`` fraction
    (the features the cut itself creates near the scan's boundary match
    nothing on the complete model).  Small when the partial is a piece of the
    full shape; not symmetric.

    Parameters
    ----------
    partial, full : FeatureSet
    scales : {"small", "spectral", "both"}
        ``"small"`` (default): only the exact small-time HKS, which a piece
        shares with the whole; the spectral scales of a partial scan see its
        missing part.
    times : ndarray, optional
        Spectral times; defaults to :func:`common_times`.
    normalize : {"local", "heat_trace"}
    trim : float
        Fraction of the partial's features kept, in (0, 1].

    Returns
    -------
    float
        ``inf`` if either side has no features.
    """
    if not 0 < trim <= 1:
        raise HKSError("trim must be in (0, 1]", trim=trim)
    if len(partial) == 0 or len(full) == 0:
        return math.inf
    D = descriptor_distances(*pair_descriptors(partial, full, scales=scales,
                                               normalize=normalize, times=times))
    inner = ~partial.near_boundary
    if inner.any():  # features on the cut describe the cut; if all are, use them anyway
        D = D[inner]
    best = np.sort(D.min(axis=1))
    keep = max(1, math.ceil(trim * best.shape[0]))
    return float(best[:keep].mean())


def feature_distance(a: FeatureSet, b: FeatureSet, *, scales: Scales = "both",
                     times: np.ndarray | None = None, normalize: LocalNormalization = "local",
                     trim: float = 0.75) -> float:
    """Symmetric version of :func:`partial_distance`: the larger of both directions."""
    t = common_times(a, b) if times is None else times
    return max(partial_distance(a, b, scales=scales, times=t, normalize=normalize, trim=trim),
               partial_distance(b, a, scales=scales, times=t, normalize=normalize, trim=trim))
