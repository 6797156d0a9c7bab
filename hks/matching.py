"""Local descriptors at persistent extrema, correspondences and partial matching.

In the spirit of Dey, Li, Luo, Wang, Wang & Wang (2010), "Persistent heat
signature for pose-oblivious matching of incomplete models": the feature
points of a cloud are the extrema of its HKS that are persistent (0-dim
persistence of superlevel sets, :mod:`hks.persistence`) and that persist over
a range of scales; each is described by its multi-scale HKS.  Maxima are the
convex corners; minima (concave corners, the rims of holes and bores) are kept
too, since the HKS, being intrinsic, does not see straight sharp edges at all.

Partial matching (:func:`partial_distance`, :func:`register`) uses the HKS to
*propose* correspondences and the shape to *verify* them: triangles of
candidate matches that preserve distances give rigid poses, and the pose under
which the scan's points lie on the model (trimmed point-to-plane ICP) scores the
pair.  A piece of a part lies exactly on that part and on no other, whatever
the cut; descriptor distances alone ranked the right part first for only about
a third of the scans of bench/matching.py (see the comment above
:data:`REGISTRATION_KEEP`).

What the worker stores per cloud is a :class:`FeatureSet` (:meth:`FeatureSet.as_arrays`):
the feature points, the rows of the eigenvector matrix at them (``m x k``, a
few kB), their exact small-time HKS, and a farthest-point sample of the cloud
(SAMPLE_POINTS points, ~32 kB) for the verification.  From the rows the HKS of
the features at *any* spectral time is one small matrix product, so a pair of
clouds is compared on a time grid common to both without touching the
per-point arrays.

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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from scipy import sparse, special
from scipy.spatial import cKDTree

from .errors import HKSError
from .laplacian import LaplacianOperator, estimate_operator
from .neighbors import local_frames
from .persistence import MaximumTrack, smooth_on_graph, symmetric_graph, track_maxima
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
Extrema = Literal["both", "max"]
PartialMethod = Literal["registration", "descriptor"]

FEATURE_SET_VERSION = 2
_SCALAR_FIELDS = ("area", "sample_spacing", "spacing")

# farthest-point sample stored per cloud for the rigid verification of partial
# matches: 1024 points (24 kB) resolve parts of 5-20k points to ~2 spacings
SAMPLE_POINTS = 1024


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
    sign : ndarray of shape (m,), int64
        ``+1`` for a maximum of the HKS, ``-1`` for a minimum (concave corners,
        the rims of holes); only features of one sign are matched together.
    sample : ndarray of shape (s, 3)
        A farthest-point sample of the cloud (its shape, for the rigid
        verification of :func:`register`; ``s <= SAMPLE_POINTS``).
    sample_index : ndarray of shape (s,), int64
        Point indices of the sample.
    sample_spacing : float
        ``sqrt(area / s)``.
    spacing : float
        The cloud's sampling size ``sqrt(mean point area)``: the unit of feature
        localisation in :func:`register`.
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
    sign: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    sample: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    sample_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    sample_spacing: float = math.nan
    spacing: float = math.nan

    def __post_init__(self) -> None:
        if self.sign.shape[0] != self.points.shape[0]:  # made without signs: all maxima
            object.__setattr__(self, "sign", np.ones(self.points.shape[0], dtype=np.int64))

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def subset(self, rows: np.ndarray) -> FeatureSet:
        """The features at ``rows`` (indices or a boolean mask); the sample is kept."""
        r = np.arange(len(self))[np.asarray(rows)]
        return replace(
            self,
            points=self.points[r],
            xyz=self.xyz[r],
            persistence=self.persistence[r],
            scale_range=self.scale_range[r],
            rows=self.rows[r],
            small_t=self.small_t[r],
            near_boundary=self.near_boundary[r],
            sign=self.sign[r],
        )

    def as_arrays(self) -> dict[str, np.ndarray]:
        """Every field as an array (what the worker stores, e.g. in one ``.npz``)."""
        out = {f.name: np.asarray(getattr(self, f.name)) for f in fields(self)}
        out["version"] = np.asarray(FEATURE_SET_VERSION)
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> FeatureSet:
        """Inverse of :meth:`as_arrays`.

        Raises
        ------
        HKSError
            Arrays written by another version.
        """
        version = int(np.asarray(arrays.get("version", -1)))
        if version != FEATURE_SET_VERSION:
            raise HKSError(
                f"feature set version {version}, this library reads {FEATURE_SET_VERSION}",
                version=version,
            )
        kw: dict[str, Any] = {}
        for f in fields(cls):
            v = np.asarray(arrays[f.name])
            kw[f.name] = float(v) if f.name in _SCALAR_FIELDS else v.copy()
        return cls(**kw)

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


def boundary_points(
    points: np.ndarray, *, n_neighbors: int = 24, max_gap: float = 0.6 * math.pi
) -> np.ndarray:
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


def farthest_point_sample(points: np.ndarray, count: int) -> np.ndarray:
    """Indices of a farthest-point sample, starting from the point farthest from the centroid.

    Deterministic and independent of the pose (only distances enter); ties go
    to the lower index.

    Returns
    -------
    ndarray of shape (min(count, n),), int64
    """
    P = np.asarray(points, dtype=np.float64)
    n = P.shape[0]
    k = min(max(int(count), 0), n)
    out = np.empty(k, dtype=np.int64)
    if k == 0:
        return out
    i = int(np.argmax(np.linalg.norm(P - P.mean(axis=0), axis=1)))
    d = np.full(n, np.inf)
    for r in range(k):
        out[r] = i
        d = np.minimum(d, np.einsum("ij,ij->i", P - P[i], P - P[i]))
        i = int(np.argmax(d))
    return out


def _scan_boundary(
    points: np.ndarray, flagged: np.ndarray, *, k: int = 12, chain: int = 2
) -> np.ndarray:
    """Flagged points with at least ``chain`` flagged among their ``k`` nearest.

    A scan's boundary is a curve of flagged points; the isolated flags that
    :func:`boundary_points` leaves at sharp features and sampling gaps (~1.2 %
    of the points of complete engineering parts, measured on 8 families) are
    not, and dropping them halves the false alarms (0.7 % left, against 2-5 %
    flagged on partial scans).
    """
    if not flagged.any():
        return flagged
    nb = cKDTree(points).query(points, k=min(k + 1, points.shape[0]))[1][:, 1:]
    return np.asarray(flagged & (flagged[nb].sum(axis=1) >= chain))


def feature_set(
    eigenvalues: np.ndarray,
    eigenvectors: np.ndarray,
    mass: np.ndarray,
    neighbors: np.ndarray | sparse.spmatrix,
    points: np.ndarray,
    *,
    operator: LaplacianOperator | None = None,
    n_scales: int = 16,
    min_persistence: float = 0.02,
    smoothing_steps: int = 1,
    max_features: int = 64,
    extrema: Extrema = "both",
    sample_points: int | None = None,
) -> FeatureSet:
    """Persistent, multi-scale HKS extrema of a cloud (the worker computes this once).

    Extrema are tracked (:func:`hks.persistence.track_maxima`, on ``H`` for
    maxima and on ``-H`` for minima) over ``n_scales`` log-spaced times between
    ``4 ln10 / lambda_k`` and ``4 ln10 / lambda_1`` on the HKS smoothed by
    ``smoothing_steps`` area-weighted neighbourhood averages; each track gives
    one feature, at the point where it was most persistent.  Tracks are ranked
    by how many scales they span, then by their best persistence, maxima and
    minima together.

    Minima matter on engineering parts: the HKS is intrinsic, so a straight
    sharp edge is invisible to it, and besides convex corners (maxima) what it
    sees are concave corners and the rims of holes and bores (the plane side of
    a rim carries negative geodesic curvature), i.e. minima.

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
        Relative persistence (fraction of each scale's value range) an extremum
        needs at a scale to count there.
    smoothing_steps : int
    max_features : int
    extrema : {"both", "max"}
        ``"max"``: maxima only (the original Dey et al. features).
    sample_points : int, optional
        Size of the stored farthest-point sample (default SAMPLE_POINTS).

    Returns
    -------
    FeatureSet
    """
    if extrema not in ("both", "max"):
        raise HKSError(f"unknown extrema {extrema!r}; use both or max", extrema=extrema)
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
    signs = (1, -1) if extrema == "both" else (1,)
    ranked: list[tuple[tuple[int, float, int, int], int, MaximumTrack]] = []
    for sgn in signs:
        for tr in track_maxima(sgn * Hs, g, min_persistence=min_persistence):
            key = (-tr.length, -float(np.max(tr.persistence)), tr.first_scale, int(tr.points[0]))
            ranked.append((key, sgn, tr))
    ranked.sort(key=lambda r: r[0])
    chosen: list[int] = []
    sign: list[int] = []
    pers: list[float] = []
    ranges: list[tuple[float, float]] = []
    for _, sgn, tr in ranked:
        x = tr.point
        if x in chosen:
            continue
        chosen.append(x)
        sign.append(sgn)
        pers.append(float(np.max(tr.persistence)))
        ranges.append((float(times[tr.first_scale]), float(times[tr.last_scale])))
        if len(chosen) >= max_features:
            break
    idx = np.asarray(chosen, dtype=np.int64)
    op = operator if operator is not None else estimate_operator(pts)
    area = float(np.sum(mass))
    expo = small_time_grid(op.t, area)
    small = small_time_signature(
        op.L, np.asarray(op.M.diagonal()), idx, np.exp2(expo / SMALL_T_STEPS_PER_OCTAVE), points=pts
    )
    near = np.zeros(idx.shape[0], dtype=bool)
    bnd = (
        np.flatnonzero(_scan_boundary(pts, boundary_points(pts)))
        if idx.size
        else np.zeros(0, dtype=np.int64)
    )
    if bnd.size:
        # within one diffusion length sqrt(4 t) of the largest small time, and
        # at least 3 boundary points there (single ones are sampling gaps)
        t_top = np.exp2(expo[-1] / SMALL_T_STEPS_PER_OCTAVE) if expo.size else op.t
        counts = cKDTree(pts[bnd]).query_ball_point(
            pts[idx], r=2.0 * math.sqrt(t_top), return_length=True
        )
        near = np.asarray(counts) >= 3
    n_s = SAMPLE_POINTS if sample_points is None else int(sample_points)
    sample_index = farthest_point_sample(pts, n_s)
    sample = pts[sample_index]
    return FeatureSet(
        points=idx,
        xyz=pts[idx],
        persistence=np.asarray(pers, dtype=np.float64),
        scale_range=np.asarray(ranges, dtype=np.float64).reshape(-1, 2),
        rows=phi[idx].copy(),
        eigenvalues=lam.copy(),
        area=area,
        small_t_exponents=expo,
        small_t=small,
        near_boundary=near,
        sign=np.asarray(sign, dtype=np.int64),
        sample=sample,
        sample_index=sample_index,
        sample_spacing=math.sqrt(area / max(sample.shape[0], 1)),
        spacing=math.sqrt(area / max(pts.shape[0], 1)),
    )


def features_of(
    result: AnalysisResult,
    *,
    operator: LaplacianOperator | None = None,
    **kwargs: int | float | str,
) -> FeatureSet:
    """:func:`feature_set` of an :class:`hks.AnalysisResult`.

    The operator is ``operator``, else the result's own, else rebuilt with the
    result's method and heat time.
    """
    op = operator if operator is not None else result.operator
    if op is None:
        diag = result.diagnostics
        op = estimate_operator(
            result.cloud.points, method=diag.get("method", "spcl"), t=diag.get("t")
        )
    return feature_set(
        result.eigenvalues,
        result.eigenvectors,
        result.mass,
        result.neighbors,
        result.cloud.points,
        operator=op,
        **kwargs,  # type: ignore[arg-type]
    )


def common_times(
    a: FeatureSet, b: FeatureSet, *, n_times: int = 8, span: float = 0.5
) -> np.ndarray:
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


def local_descriptors(
    features: FeatureSet, times: np.ndarray, *, normalize: LocalNormalization = "local"
) -> np.ndarray:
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


def pair_descriptors(
    a: FeatureSet,
    b: FeatureSet,
    *,
    scales: Scales = "small",
    normalize: LocalNormalization = "local",
    times: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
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
        common, ia, ib = np.intersect1d(
            a.small_t_exponents, b.small_t_exponents, assume_unique=True, return_indices=True
        )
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


def match_features(
    a: FeatureSet,
    b: FeatureSet,
    *,
    scales: Scales = "both",
    times: np.ndarray | None = None,
    normalize: LocalNormalization = "local",
    mutual: bool = True,
    max_distance: float | None = None,
    score_scale: float = 0.1,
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
    D = descriptor_distances(
        *pair_descriptors(a, b, scales=scales, normalize=normalize, times=times)
    )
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
    return Correspondences(
        a_index=a.points[i][order],
        b_index=b.points[j][order],
        score=score[order],
        distance=d[order],
    )


def partial_distance(
    partial: FeatureSet,
    full: FeatureSet,
    *,
    method: PartialMethod = "registration",
    scales: Scales = "small",
    times: np.ndarray | None = None,
    normalize: LocalNormalization = "local",
    trim: float = 0.75,
) -> float:
    """Directed distance from a (possibly partial) scan to a complete model.

    ``method="registration"`` (default): the residual of :func:`register`, the
    trimmed point-to-plane distance of the scan to the model under the best
    rigid pose that the HKS features propose (in units of the scan's sampling
    size).  Measured on 8 families of engineering parts, 20-40 % cut away: the
    right part ranked first for 0.84-0.97 of the scans (see bench/matching.py).

    ``method="descriptor"``: the mean, over the partial's features, of the
    distance to the nearest feature of the full model, after dropping the worst
    ``1 - trim`` fraction (the features the cut itself creates near the scan's
    boundary match nothing on the complete model).  Pose-free and cheap, but
    measured at 0.34 on the same benchmark; use it to shortlist.

    Both are small when the partial is a piece of the full shape; not symmetric.

    Parameters
    ----------
    partial, full : FeatureSet
    method : {"registration", "descriptor"}
    scales : {"small", "spectral", "both"}
        Descriptor method only.  ``"small"`` (default): only the exact
        small-time HKS, which a piece shares with the whole; the spectral scales
        of a partial scan see its missing part.
    times : ndarray, optional
        Spectral times; defaults to :func:`common_times`.
    normalize : {"local", "heat_trace"}
    trim : float
        Fraction of the partial's features kept, in (0, 1] (descriptor method).

    Returns
    -------
    float
        ``inf`` if either side has no features (or no pose was found).
    """
    if method == "registration":
        return register(partial, full).residual
    if method != "descriptor":
        raise HKSError(f"unknown method {method!r}; use registration or descriptor", method=method)
    if not 0 < trim <= 1:
        raise HKSError("trim must be in (0, 1]", trim=trim)
    if len(partial) == 0 or len(full) == 0:
        return math.inf
    D = descriptor_distances(
        *pair_descriptors(partial, full, scales=scales, normalize=normalize, times=times)
    )
    D[partial.sign[:, None] != full.sign[None, :]] = np.inf
    inner = ~partial.near_boundary
    if inner.any():  # features on the cut describe the cut; if all are, use them anyway
        D = D[inner]
    best = np.sort(D.min(axis=1))
    best = best[np.isfinite(best)]
    if best.size == 0:
        return math.inf
    keep = max(1, math.ceil(trim * best.shape[0]))
    return float(best[:keep].mean())


def feature_distance(
    a: FeatureSet,
    b: FeatureSet,
    *,
    scales: Scales = "both",
    times: np.ndarray | None = None,
    normalize: LocalNormalization = "local",
    trim: float = 0.75,
) -> float:
    """Symmetric descriptor distance: the larger of both directions of
    :func:`partial_distance` with ``method="descriptor"``."""
    t = common_times(a, b) if times is None else times
    return max(
        partial_distance(
            a, b, method="descriptor", scales=scales, times=t, normalize=normalize, trim=trim
        ),
        partial_distance(
            b, a, method="descriptor", scales=scales, times=t, normalize=normalize, trim=trim
        ),
    )


# --- rigid verification of partial matches ------------------------------------------
#
# Descriptor distances alone did not separate the parts: measured on 8 families of
# engineering parts with 20-40 % cut away (bench/matching.py), the directed
# feature distance ranked the right part first for 0.34 of the scans (small-time
# HKS), 0.47 (small + spectral); dense small-time descriptors at 160-384 sample
# points did no better (0.28-0.37), nor did their distributions (<= 0.50).  The
# HKS is intrinsic, so straight sharp edges are invisible to it, and at the
# scales a cut leaves intact its per-point noise (~0.05 in log units between two
# samplings) is as large as the differences between parts.  What a partial scan
# does share exactly with its complete model is its *shape*: the HKS gives
# candidate correspondences, triples of them that preserve distances give rigid
# poses (RANSAC over triangles), and the pose under which the scan's points lie
# on the model's surface (trimmed point-to-plane ICP) decides.  A wrong part has
# no pose that makes a 60-80 % piece of another part lie on it.

REGISTRATION_KEEP = 0.8  # fraction of the scan's points scored (the rest: noise, the cut)
REGISTRATION_SOURCE = 384  # scan points used by ICP (a farthest-point prefix)
MAX_TRIANGLES = 4000


@dataclass(frozen=True)
class Registration:
    """The rigid pose under which a (partial) scan best lies on a model, and its quality.

    Attributes
    ----------
    rotation : ndarray of shape (3, 3)
    translation : ndarray of shape (3,)
        ``x_model = rotation @ x_scan + translation`` (analysed-cloud frames).
    residual : float
        Trimmed RMS point-to-plane distance of the scan's sample to the model's,
        over the best REGISTRATION_KEEP of the points, in units of the scan's
        sampling size (``inf`` when no pose was found).  Near 0.3-0.5 for the
        right part with 0.3 % noise; several units for a wrong one.
    overlap : float
        Fraction of the scan's sample within two model sample spacings of the
        model after alignment.
    inliers : int
        Scan features whose candidate match the pose confirms.
    correspondences : Correspondences
        Feature pairs (scan point index, model point index) within the matching
        tolerance after alignment, scored ``exp(-(d / tol)^2)``.
    """

    rotation: np.ndarray
    translation: np.ndarray
    residual: float
    overlap: float
    inliers: int
    correspondences: Correspondences


def _kabsch(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched least-squares rigid maps ``R a + t ~ b`` of point sets (h, k, 3)."""
    ca, cb = A.mean(axis=1, keepdims=True), B.mean(axis=1, keepdims=True)
    Hm = np.einsum("hki,hkj->hij", A - ca, B - cb)
    U, _, Vt = np.linalg.svd(Hm)
    V = np.swapaxes(Vt, 1, 2)
    det = np.linalg.det(V @ np.swapaxes(U, 1, 2))
    D = np.broadcast_to(np.eye(3), Hm.shape).copy()
    D[:, 2, 2] = np.sign(det)
    R = V @ D @ np.swapaxes(U, 1, 2)
    t = cb[:, 0] - np.einsum("hij,hj->hi", R, ca[:, 0])
    return R, t


def _rodrigues(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(th) * K + (1.0 - math.cos(th)) * (K @ K)


def _normals(points: np.ndarray, tree: cKDTree, k: int = 12) -> np.ndarray:
    k = min(k, points.shape[0] - 1)
    _, nb = tree.query(points, k=k + 1)
    Q = points[nb] - points[nb].mean(axis=1, keepdims=True)
    return np.linalg.eigh(np.einsum("nki,nkj->nij", Q, Q))[1][:, :, 0]


def _icp(
    src: np.ndarray,
    dst: np.ndarray,
    tree: cKDTree,
    normals: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    gate: float,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Trimmed point-to-plane ICP; returns the pose and the final per-point errors.

    Each step keeps the REGISTRATION_KEEP closest pairs, linearises the rotation
    and solves the 6x6 normal equations; it stops when a step moves the points
    by less than 1e-4 of ``gate``.  A point farther than ``gate`` from every
    model point counts ``gate``.
    """
    extent = float(np.linalg.norm(np.ptp(src, axis=0))) if src.shape[0] else 1.0
    keep = max(6, int(REGISTRATION_KEEP * src.shape[0]))
    for _ in range(iterations):
        X = src @ R.T + t
        d, j = tree.query(X)
        o = np.argsort(d, kind="stable")[:keep]
        n, q, x = normals[j[o]], dst[j[o]], X[o]
        J = np.hstack([np.cross(x, n), n])
        r = np.einsum("ij,ij->i", n, q - x)
        step = np.linalg.lstsq(J.T @ J + 1e-12 * np.eye(6), J.T @ r, rcond=None)[0]
        dR = _rodrigues(step[:3])
        R, t = dR @ R, dR @ t + step[3:]
        if float(np.linalg.norm(step[:3])) * extent + float(np.linalg.norm(step[3:])) < 1e-4 * gate:
            break
    X = src @ R.T + t
    d, j = tree.query(X)
    err = np.where(d <= gate, np.abs(np.einsum("ij,ij->i", normals[j], X - dst[j])), gate)
    return R, t, err


def register(
    partial: FeatureSet,
    full: FeatureSet,
    *,
    candidates: int = 5,
    tolerance: float = 4.0,
    hypotheses: int = 8,
    iterations: int = 30,
) -> Registration:
    """Rigidly align a (partial) scan to a complete model through its HKS features.

    1. Candidate matches: each scan feature away from the scan boundary (all of
       them when fewer than 3 are) with its ``candidates`` nearest model features
       of the same sign in small-time HKS descriptor space.
    2. Poses: every triangle of candidate matches whose three pairwise distances
       agree within ``tolerance`` spacings (and is not degenerate) gives a rigid
       pose (Kabsch); poses are ranked by how many scan features they confirm.
    3. The ``hypotheses`` best poses are refined by trimmed point-to-plane ICP of
       the scan's sample onto the model's; the lowest residual wins.

    Parameters
    ----------
    partial, full : FeatureSet
        Made by :func:`feature_set` (they need their ``sample``).
    candidates : int
    tolerance : float
        Feature localisation tolerance in units of the larger of the two clouds'
        spacings.
    hypotheses : int
    iterations : int
        ICP steps per pose.

    Returns
    -------
    Registration
        ``residual = inf`` with fewer than three features on either side.  When
        no triangle agrees (features too few or too coarse), ICP starts from the
        four principal-axes alignments instead.
    """
    none = Registration(np.eye(3), np.zeros(3), math.inf, 0.0, 0, _no_correspondences())
    if len(partial) < 3 or len(full) < 3 or partial.sample.shape[0] < 6 or full.sample.shape[0] < 6:
        return none
    A, B = pair_descriptors(partial, full, scales="small")
    D = descriptor_distances(A, B)
    D[partial.sign[:, None] != full.sign[None, :]] = np.inf
    # every scan feature proposes candidates, those on the cut too: a real feature
    # near the cut keeps its position even where its descriptor is perturbed, and
    # the spurious ones the cut creates only add triangles that the ICP residual
    # rejects (using only features away from the cut left too few on 5 of 32 scans)
    rows = np.arange(len(partial))
    kk = min(int(candidates), len(full))
    order = np.argsort(D[rows], axis=1, kind="stable")[:, :kk]
    ci = np.repeat(rows, kk)
    cj = order.ravel()
    ok = np.isfinite(D[ci, cj])
    ci, cj = ci[ok], cj[ok]
    # best descriptor matches first, so that the triangle cap keeps the likeliest
    first = np.argsort(D[ci, cj], kind="stable")
    ci, cj = ci[first], cj[first]
    spacing = max(
        _finite(partial.spacing, partial.sample_spacing), _finite(full.spacing, full.sample_spacing)
    )
    tol = float(tolerance) * spacing
    pa, pb = partial.xyz[ci], full.xyz[cj]
    da = np.linalg.norm(pa[:, None] - pa[None], axis=2)
    db = np.linalg.norm(pb[:, None] - pb[None], axis=2)
    cons = (
        (np.abs(da - db) < tol)
        & (ci[:, None] != ci[None])
        & (cj[:, None] != cj[None])
        & (da > 2.0 * tol)
    )
    tri = _triangles(cons, pa, 2.0 * tol * tol)
    if tri.shape[0]:
        R, t = _kabsch(pa[tri], pb[tri])
        X = np.einsum("hij,nj->hni", R, pa) + t[:, None]
        hit = np.linalg.norm(X - pb[None], axis=2) < tol
        score = np.array([np.unique(ci[h]).size for h in hit])
    else:  # too few or too coarse features (a sphere of 300 points): principal axes
        R, t = _principal_poses(partial.sample, full.sample)
        score = np.zeros(R.shape[0], dtype=np.int64)
    best = np.argsort(-score, kind="stable")[: max(int(hypotheses), 1)]
    src = partial.sample[:REGISTRATION_SOURCE]
    dst = full.sample
    tree = cKDTree(dst)
    normals = _normals(dst, tree)
    gate = 2.0 * full.sample_spacing
    # coarse to fine: every pose a few steps on a third of the points, the two best
    # to convergence on all of them (the same ranking at a quarter of the cost)
    coarse = []
    for h in best.tolist():
        Rh, th, err = _icp(
            src[: REGISTRATION_SOURCE // 3],
            dst,
            tree,
            normals,
            R[h],
            t[h],
            gate,
            max(iterations // 4, 1),
        )
        coarse.append((_trimmed_rms(err), h, Rh, th))
    coarse.sort(key=lambda c: (c[0], c[1]))
    found: tuple[float, np.ndarray, np.ndarray, np.ndarray, int] | None = None
    for _, h, Rh, th in coarse[:2]:
        Rh, th, err = _icp(src, dst, tree, normals, Rh, th, gate, iterations)
        res = _trimmed_rms(err)
        if found is None or res < found[0]:
            found = (res, Rh, th, err, int(score[h]))
    assert found is not None
    res, Rb, tb, err, n_in = found
    unit = _finite(partial.sample_spacing, spacing)
    # correspondences: each scan feature with its nearest same-sign model feature
    Xf = partial.xyz @ Rb.T + tb
    dd = np.linalg.norm(Xf[:, None] - full.xyz[None], axis=2)
    dd[partial.sign[:, None] != full.sign[None, :]] = np.inf
    j = np.argmin(dd, axis=1)
    d = dd[np.arange(len(partial)), j]
    m = d < tol
    sc = np.exp(-((d[m] / tol) ** 2))
    o = np.lexsort((partial.points[m], -sc))
    corr = Correspondences(
        a_index=partial.points[m][o], b_index=full.points[j[m]][o], score=sc[o], distance=d[m][o]
    )
    return Registration(
        rotation=Rb,
        translation=tb,
        residual=res / unit,
        overlap=float(np.mean(err < gate)),
        inliers=n_in,
        correspondences=corr,
    )


def _principal_poses(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 4 proper rotations aligning the principal axes of two point sets, centroids
    matched: starting poses when no feature triangle agrees (exact for complete
    copies, a rough start for a partial scan)."""

    def frame(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = P.mean(axis=0)
        return c, np.linalg.eigh((P - c).T @ (P - c))[1]

    cs, Fs = frame(src)
    cd, Fd = frame(dst)
    Rs, ts = [], []
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        S = np.diag([sx, sy, sx * sy * np.linalg.det(Fd) * np.linalg.det(Fs)])
        R = Fd @ S @ Fs.T
        Rs.append(R)
        ts.append(cd - R @ cs)
    return np.asarray(Rs), np.asarray(ts)


def _trimmed_rms(err: np.ndarray) -> float:
    kept = np.sort(err)[: max(1, int(REGISTRATION_KEEP * err.shape[0]))]
    return float(np.sqrt(np.mean(kept**2)))


def _finite(x: float, fallback: float) -> float:
    return float(x) if math.isfinite(x) and x > 0 else float(fallback)


def _no_correspondences() -> Correspondences:
    empty = np.zeros(0, dtype=np.int64)
    return Correspondences(empty, empty.copy(), np.zeros(0), np.zeros(0))


def _triangles(cons: np.ndarray, pts: np.ndarray, min_area2: float) -> np.ndarray:
    """Triangles ``u < v < w`` of a consistency graph, first by ``u``, at most MAX_TRIANGLES.

    Degenerate ones (twice the area squared below ``min_area2``, e.g. three
    features on one line of a shaft) give no stable rotation and are skipped.
    """
    out: list[np.ndarray] = []
    total = 0
    n = cons.shape[0]
    upper = np.triu(cons, 1)
    for u in range(n):
        nb = np.flatnonzero(upper[u])
        if nb.size < 2:
            continue
        sub = np.triu(cons[np.ix_(nb, nb)], 1)
        vi, wi = np.nonzero(sub)
        if vi.size == 0:
            continue
        tri = np.column_stack([np.full(vi.size, u), nb[vi], nb[wi]])
        e1 = pts[tri[:, 1]] - pts[tri[:, 0]]
        e2 = pts[tri[:, 2]] - pts[tri[:, 0]]
        area2 = np.einsum("ij,ij->i", np.cross(e1, e2), np.cross(e1, e2))
        tri = tri[area2 > min_area2**2]
        out.append(tri)
        total += tri.shape[0]
        if total >= MAX_TRIANGLES:
            break
    if not out:
        return np.zeros((0, 3), dtype=np.int64)
    return np.concatenate(out)[:MAX_TRIANGLES]


def rank_partial(
    partial: FeatureSet, library: Sequence[FeatureSet], *, shortlist: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Rank complete models for a (partial) scan, best first (``similar?mode=partial``).

    Parameters
    ----------
    partial : FeatureSet
    library : sequence of FeatureSet
    shortlist : int, optional
        Register only against the ``shortlist`` models nearest by the pose-free
        descriptor distance (the others follow, ranked by it, with distance
        ``inf``); default all.  Registration costs ~50-100 ms a pair.

    Returns
    -------
    order : ndarray of shape (m,), int64
        Library indices, nearest first (ties by index).
    distances : ndarray of shape (m,)
        :func:`partial_distance` (registration residual) in that order.
    """
    m = len(library)
    d = np.full(m, np.inf)
    todo = np.arange(m)
    if shortlist is not None and shortlist < m:
        pre = np.array([partial_distance(partial, f, method="descriptor") for f in library])
        todo = np.lexsort((np.arange(m), pre))[: max(int(shortlist), 0)]
    for i in todo.tolist():
        d[i] = register(partial, library[i]).residual
    order = np.lexsort((np.arange(m), d)).astype(np.int64)
    return order, d[order]


def sample_correspondences(
    partial: FeatureSet,
    full: FeatureSet,
    registration: Registration,
    *,
    max_distance: float | None = None,
) -> Correspondences:
    """Dense correspondences of a registration: each scan sample point and its model point.

    The scan's farthest-point sample is moved by the registration's pose and
    paired with the nearest point of the model's sample; pairs farther apart
    than ``max_distance`` (default two model sample spacings) are dropped.

    Returns
    -------
    Correspondences
        Point indices of both clouds, scored ``exp(-(d / max_distance)^2)``,
        best first.
    """
    if (
        not math.isfinite(registration.residual)
        or partial.sample.shape[0] == 0
        or full.sample.shape[0] == 0
    ):
        return _no_correspondences()
    gate = 2.0 * full.sample_spacing if max_distance is None else float(max_distance)
    X = partial.sample @ registration.rotation.T + registration.translation
    d, j = cKDTree(full.sample).query(X)
    m = d <= gate
    sc = np.exp(-((d[m] / gate) ** 2))
    a = partial.sample_index[m]
    o = np.lexsort((a, -sc))
    return Correspondences(
        a_index=a[o], b_index=full.sample_index[j[m]][o], score=sc[o], distance=d[m][o]
    )
