"""Feature sets: what partial matching knows of a cloud, and their versioned codec.

In the spirit of Dey, Li, Luo, Wang, Wang & Wang (2010), "Persistent heat
signature for pose-oblivious matching of incomplete models": the feature
points of a cloud are the extrema of its HKS that are persistent (0-dim
persistence of superlevel sets, :mod:`hks.persistence`) and that persist over
a range of scales; each is described by its multi-scale HKS.  Maxima are the
convex corners; minima (concave corners, the rims of holes and bores) are kept
too, since the HKS, being intrinsic, does not see straight sharp edges at all.

What the worker stores per cloud is a :class:`FeatureSet` (:meth:`FeatureSet.as_arrays`):
the feature points, the rows of the eigenvector matrix at them (``m x k``, a
few kB), their exact small-time HKS, and a farthest-point sample of the cloud
(SAMPLE_POINTS points, ~32 kB) for the verification.  From the rows the HKS of
the features at *any* spectral time is one small matrix product, so a pair of
clouds is compared on a time grid common to both without touching the
per-point arrays.

The codec (:meth:`FeatureSet.as_arrays` / :meth:`FeatureSet.from_arrays`) is
versioned (:data:`FEATURE_SET_VERSION`); the worker stores feature sets with it
(``jobs.artifacts``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from .errors import HKSError
from .farthest_points import farthest_point_sample
from .laplacian import LaplacianOperator, estimate_operator
from .persistence import MaximumTrack, smooth_on_graph, symmetric_graph, track_maxima
from .scan_boundary import _scan_boundary, boundary_points
from .signature import LN10x4
from .small_time import SMALL_T_STEPS_PER_OCTAVE, small_time_grid, small_time_signature

if TYPE_CHECKING:
    from .pipeline import AnalysisResult


Extrema = Literal["both", "max"]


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
