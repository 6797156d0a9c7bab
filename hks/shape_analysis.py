"""Shape analysis of an analysed cloud: everything the service's analysis queries read.

One implementation, used by the worker for every stored cloud
(:func:`analyse_shape`) and by callers of the library for one scale
(:func:`maxima_of`):

* one-ring maxima of the raw HKS at every scale (one compiled pass,
  :func:`hks.one_ring.one_ring_maxima_all_scales`);
* persistence diagrams of the HKS smoothed by ``SMOOTHING_STEPS`` area-weighted
  neighbourhood averages (:mod:`hks.persistence`): each maximum's persistence, its
  sub-sample position (:func:`hks.refinement.refine_maxima`: an HKS peak fit fused
  with the sharp features of the surface; a cube's corners to 0.031 of an edge of 2
  at 1 % noise, against 0.101 for the samples) and the scale range over which it
  persists (:func:`hks.persistence.track_maxima`);
* the default segmentation (ToMATo at the largest persistence gap, at large t);
* the feature set for partial matching (:func:`hks.feature_sets.features_of`) and
  the global descriptor (:func:`hks.descriptors.descriptor_of`).

Costs (measured on a busy 2-core machine, cube of 1e4 points with 1 % noise, 100
eigenpairs, 100 scales): a persistence diagram of the smoothed HKS costs ~9 ms at
1e4 points and ~0.1 s at 1e5, tracking as much again, and refining a maximum
~3 ms; all 100 scales came to 3-6 s at 1e4 points (16 s for the refinement alone
with the machine loaded) and ~25 s at 1e5.  So diagrams, tracks and refined
positions are computed at every stored scale only while n_points * n_scales <=
PERSISTENCE_BUDGET (the small clouds), else at PERSISTENCE_SCALES evenly spaced
columns (the times are log-spaced, so evenly in log t), always including the
default "large t" column.  A query at another scale is answered at the nearest
column that has a diagram, and says which it used.  One-ring maxima at all 100
scales take ~1.1 s at 1e5 points (against ~2.4 s for 100 NumPy passes), so every
one-ring query is a slice.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from scipy import sparse

from .descriptors import GlobalDescriptor, InsufficientSpectrumError, descriptor_of
from .errors import HKSError
from .feature_sets import FeatureSet, features_of
from .one_ring import one_ring_maxima_all_scales
from .persistence import (
    PersistenceDiagram,
    merge_sweep,
    persistence_diagram,
    persistent_maxima,
    smooth_on_graph,
    symmetric_graph,
    track_maxima,
)
from .refinement import SNAP_KINDS, refine_maxima
from .scales import DEFAULT_SCALE, large_t_scale, resolve_scale
from .segmentation import Segmentation, segment

if TYPE_CHECKING:  # the pipeline does not import this module; avoid the cycle at run time
    from .cleaning import PointCloud
    from .pipeline import AnalysisResult

MaximaKind = Literal["persistent", "one_ring"]
Cut = Literal["threshold", "gap"]

PERSISTENCE_BUDGET = 500_000
PERSISTENCE_SCALES = 16
#: maxima refined to sub-sample positions per diagram scale (the most persistent,
#: with at least REFINE_MIN_RELATIVE of the value range), at REFINE_SCALES of the
#: diagram columns (evenly spaced, the default column included): 3-30 ms each
REFINE_MAX = 16
REFINE_SCALES = 6
REFINE_MIN_RELATIVE = 0.01
#: relative persistence a maximum needs at a scale to be tracked there
TRACK_MIN_RELATIVE = 0.02
SMOOTHING_STEPS = 1
#: scales (log-evenly spaced columns) over which :func:`maxima_of` tracks maxima
#: to give each its scale range
TRACK_SCALES = 20
#: above this many points the feature set for partial matching is not computed
#: (such clouds answer 409 to partial matching): the core's ``features_of``, with
#: its Chebyshev small-time HKS, takes ~1 s at 1e4 points, 5 s at 4e4 and 20 s at
#: 1e5 on the 2-core machine (it was 1-3 min at 1e5 with expm_multiply).
FEATURE_SET_MAX_POINTS = 120_000


@dataclass(frozen=True)
class MaximaAtScale:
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


# --- the pieces both entry points share ---------------------------------------------


def _rows(
    dg: PersistenceDiagram, raw: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unrefined rows of a diagram: point, value, sample position, snap -1."""
    idx = dg.maxima
    return raw[idx], points[idx].copy(), np.full(idx.shape[0], -1, dtype=np.int64)


def _refine(
    points: np.ndarray,
    raw: np.ndarray,
    field_: np.ndarray,
    g: sparse.csr_matrix,
    mass: np.ndarray,
    idx: np.ndarray,
    persistence: np.ndarray,
    *,
    basins: bool = True,
    snap: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-sample positions of maxima ``idx``, each fitted within its basin.

    The basins are ToMATo's at the smallest finite persistence among ``idx`` (so
    each refined maximum keeps its own basin); ``basins=False`` takes the whole
    merge tree (one-ring maxima, which are not cut by persistence).
    """
    finite = persistence[np.isfinite(persistence)]
    tau = float(finite.min()) if finite.size else np.inf
    tau = max(tau, np.finfo(np.float64).tiny) if basins else np.inf
    roots, _, _ = merge_sweep(field_, g, tau=tau)
    return refine_maxima(points, raw, idx, labels=roots, mass=mass, snap=snap)


def _track_ranges(
    smoothed: np.ndarray, g: sparse.csr_matrix, col_times: np.ndarray, min_persistence: float
) -> dict[tuple[int, int], tuple[float, float]]:
    """(column position, point) -> ``(t_first, t_last)`` of the first track through it."""
    ranges: dict[tuple[int, int], tuple[float, float]] = {}
    for tr in track_maxima(smoothed, g, min_persistence=min_persistence):
        span = (float(col_times[tr.first_scale]), float(col_times[tr.last_scale]))
        for s, x in zip(tr.scales.tolist(), tr.points.tolist(), strict=True):
            ranges.setdefault((int(s), int(x)), span)
    return ranges


def _scale_range(
    ranges: dict[tuple[int, int], tuple[float, float]], at: int, idx: np.ndarray
) -> np.ndarray:
    out = np.full((idx.shape[0], 2), np.nan)
    for i, x in enumerate(idx.tolist()):
        found = ranges.get((at, int(x)))
        if found is not None:
            out[i] = found
    return out


# --- the maxima of one scale ---------------------------------------------------------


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
    smoothing_steps: int = SMOOTHING_STEPS,
    refine: bool = True,
    snap: bool = True,
    track: bool = True,
    track_min_persistence: float = TRACK_MIN_RELATIVE,
) -> MaximaAtScale:
    """Maxima of the HKS of an analysed cloud at one scale (what ``GET .../maxima`` serves).

    Parameters
    ----------
    result : AnalysisResult
    scale, t : int or float, optional
        The column, or the time nearest in log; default by kind
        (:data:`hks.scales.DEFAULT_SCALE`: large t for persistent maxima, the
        middle scale for one-ring maxima).
    kind : {"persistent", "one_ring"}
        ``"persistent"``: maxima of the HKS smoothed by ``smoothing_steps``
        area-weighted neighbourhood averages, by decreasing persistence (on random
        samples raw one-ring maxima are many and spurious; one step removes the
        sample-level bias of the *detection* without moving the corners' basins).
        ``"one_ring"``: every one-ring maximum of the raw HKS over the symmetric
        graph, by decreasing value (persistence given too).
    min_persistence, relative, limit, cut
        As :func:`hks.persistence.persistent_maxima` (``cut="gap"`` keeps the maxima
        above the largest persistence gap); ``limit`` also applies to ``"one_ring"``.
    smoothing_steps : int
    refine : bool
        Sub-sample positions (:func:`hks.refinement.refine_maxima`, about 3 ms a
        maximum); ``False`` reports the samples.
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
    MaximaAtScale
    """
    if kind not in ("persistent", "one_ring"):
        raise HKSError(f"unknown kind {kind!r}; use persistent or one_ring", kind=kind)
    col = resolve_scale(result.times, scale=scale, t=t, default=DEFAULT_SCALE[kind])
    g = symmetric_graph(result.neighbors)
    points = result.cloud.points
    raw = np.asarray(result.signature[:, col], dtype=np.float64)
    mass = np.asarray(result.mass, dtype=np.float64)
    steps = smoothing_steps if kind == "persistent" else 0
    field_ = smooth_on_graph(raw, g, steps=steps, weights=mass)
    dg = persistence_diagram(field_, g)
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
    value, pos, how = _rows(kept, raw, points)
    if refine and idx.size:
        pos, how = _refine(
            points,
            raw,
            field_,
            g,
            mass,
            idx,
            kept.persistence,
            basins=kind == "persistent",
            snap=snap,
        )
    ranges = np.full((idx.shape[0], 2), np.nan)
    if track and idx.size:
        T = result.times.shape[0]
        cols = np.unique(
            np.concatenate([np.round(np.linspace(0, T - 1, TRACK_SCALES)), [col]]).astype(np.int64)
        )
        H = smooth_on_graph(result.signature[:, cols], g, steps=steps, weights=mass)
        at = int(np.flatnonzero(cols == col)[0])
        ranges = _scale_range(
            _track_ranges(H, g, result.times[cols], track_min_persistence), at, idx
        )
    return MaximaAtScale(
        point_index=idx,
        position=pos,
        value=value,
        persistence=kept.persistence,
        relative_persistence=kept.relative_persistence,
        scale_range=ranges,
        snap=how,
        scale=col,
        time=float(result.times[col]),
    )


# --- everything at once, for the worker ----------------------------------------------


def persistence_columns(n_points: int, times: np.ndarray) -> np.ndarray:
    """Signature columns that get a persistence diagram (ascending, default column in)."""
    n_times = int(np.asarray(times).shape[0])
    if n_times == 0:
        return np.zeros(0, dtype=np.int64)
    default = large_t_scale(n_times)
    if n_points * n_times <= PERSISTENCE_BUDGET or n_times <= PERSISTENCE_SCALES:
        return np.arange(n_times, dtype=np.int64)
    cols = np.round(np.linspace(0, n_times - 1, PERSISTENCE_SCALES)).astype(np.int64)
    return np.unique(np.concatenate([cols, [default]]))


@dataclass(frozen=True)
class DefaultSegmentation:
    """The precomputed segmentation: ToMATo at the largest gap, at large t."""

    scale: int  # the signature column
    field: np.ndarray  # (n,) the smoothed column it cuts (a custom cut re-runs on it)
    segmentation: Segmentation


@dataclass
class ShapeAnalysis:
    """What :func:`analyse_shape` computed for one cloud.

    Attributes
    ----------
    one_ring_index, one_ring_offsets : ndarray
        One-ring maxima at every scale, ragged: scale ``j``'s are
        ``one_ring_index[one_ring_offsets[j]:one_ring_offsets[j + 1]]``, by
        decreasing value.
    persistence_scales : ndarray of shape (s,), int64
        The columns that have a diagram (:func:`persistence_columns`).
    persistent : list of MaximaAtScale
        One per column of ``persistence_scales``: every maximum of the smoothed
        HKS by decreasing persistence; the most persistent refined at
        :data:`REFINE_SCALES` of the columns, scale ranges from tracks over them.
    segmentation : DefaultSegmentation
    feature_set : FeatureSet or None
        None when the cloud is too large (:data:`FEATURE_SET_MAX_POINTS`) or the
        core could not build one (the reason is in ``warnings``).
    descriptor : GlobalDescriptor or None
        None when the spectrum is too short for it (see ``warnings``).
    timings : dict of str to float
        Seconds per stage (``smooth_s``, ``track_s``, ``diagrams_s``, ``refine_s``,
        ``segment_s``, ``feature_set_s``, ``descriptor_s``, ``total_s``).
    warnings : list of str
    """

    one_ring_index: np.ndarray
    one_ring_offsets: np.ndarray
    persistence_scales: np.ndarray
    persistent: list[MaximaAtScale]
    segmentation: DefaultSegmentation
    feature_set: FeatureSet | None
    descriptor: GlobalDescriptor | None
    timings: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def analyse_shape(result: AnalysisResult, signature: np.ndarray | None = None) -> ShapeAnalysis:
    """One-ring and persistent maxima, tracks, default segmentation, feature set and
    descriptor of an analysed cloud.

    ``signature`` is ``result.signature``, best in Fortran order (each column
    contiguous; gathers from a contiguous column run ~2x faster).  A piece the
    spectrum is too short for (the global descriptor needs 30 non-zero
    eigenvalues) is left out and noted in ``warnings``; it never raises for it.
    """
    sig = np.asfortranarray(result.signature if signature is None else signature)
    timings: dict[str, float] = {}
    warnings: list[str] = []
    one_ring_index, one_ring_offsets = one_ring_maxima_all_scales(sig, result.neighbors)
    t0 = time.perf_counter()
    pts = np.asarray(result.cloud.points, dtype=np.float64)
    mass = np.asarray(result.mass, dtype=np.float64)
    times = np.asarray(result.times, dtype=np.float64)
    n = sig.shape[0]
    g = symmetric_graph(result.neighbors)
    cols = persistence_columns(n, times)
    smoothed = np.asfortranarray(
        smooth_on_graph(sig[:, cols], g, steps=SMOOTHING_STEPS, weights=mass)
    )
    timings["smooth_s"] = time.perf_counter() - t0

    # tracks over the diagram columns: (column position, point) -> scale range
    t1 = time.perf_counter()
    ranges = _track_ranges(smoothed, g, times[cols], TRACK_MIN_RELATIVE)
    timings["track_s"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    persistent: list[MaximaAtScale] = []
    refine_s = 0.0
    default_col = large_t_scale(times.shape[0])
    refine_at = set(
        np.round(np.linspace(0, len(cols) - 1, min(REFINE_SCALES, len(cols)))).astype(int).tolist()
    ) | set(np.flatnonzero(cols == default_col).tolist())
    for s, c in enumerate(cols.tolist()):
        field_ = smoothed[:, s]
        raw = np.asarray(sig[:, c])
        dg = persistence_diagram(field_, g)
        value, pos, how = _rows(dg, raw, pts)
        n_ref = min(
            REFINE_MAX, int(np.count_nonzero(dg.relative_persistence >= REFINE_MIN_RELATIVE))
        )
        if n_ref and s in refine_at:
            tr0 = time.perf_counter()
            pos[:n_ref], how[:n_ref] = _refine(
                pts, raw, field_, g, mass, dg.maxima[:n_ref], dg.persistence[:n_ref]
            )
            refine_s += time.perf_counter() - tr0
        persistent.append(
            MaximaAtScale(
                point_index=dg.maxima,
                position=pos,
                value=value,
                persistence=dg.persistence,
                relative_persistence=dg.relative_persistence,
                scale_range=_scale_range(ranges, s, dg.maxima),
                snap=how,
                scale=int(c),
                time=float(times[c]),
            )
        )
    timings["diagrams_s"] = time.perf_counter() - t2 - refine_s
    timings["refine_s"] = refine_s

    # default segmentation: the large-t column, cut at the largest persistence gap
    t3 = time.perf_counter()
    seg_field = smooth_on_graph(sig[:, default_col], g, steps=SMOOTHING_STEPS, weights=mass)
    seg = segment(seg_field, g, mass=mass)
    segmentation = DefaultSegmentation(
        scale=int(default_col), field=np.asarray(seg_field, dtype=np.float64), segmentation=seg
    )
    timings["segment_s"] = time.perf_counter() - t3

    t4 = time.perf_counter()
    fs: FeatureSet | None = None
    if n > FEATURE_SET_MAX_POINTS:
        warnings.append(
            f"no feature set for partial matching: the cloud has more than "
            f"{FEATURE_SET_MAX_POINTS} points"
        )
    else:
        try:
            fs = features_of(result, operator=getattr(result, "operator", None))
        except HKSError as e:
            warnings.append(f"no feature set for partial matching: {e}")
    timings["feature_set_s"] = time.perf_counter() - t4

    t5 = time.perf_counter()
    descriptor: GlobalDescriptor | None = None
    try:
        descriptor = descriptor_of(result)
    except InsufficientSpectrumError as e:
        warnings.append(f"no global descriptor: {e}")
    timings["descriptor_s"] = time.perf_counter() - t5
    timings["total_s"] = time.perf_counter() - t0
    return ShapeAnalysis(
        one_ring_index=one_ring_index,
        one_ring_offsets=one_ring_offsets,
        persistence_scales=cols.astype(np.int64),
        persistent=persistent,
        segmentation=segmentation,
        feature_set=fs,
        descriptor=descriptor,
        timings=timings,
        warnings=warnings,
    )
