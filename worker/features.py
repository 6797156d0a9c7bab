"""Features precomputed by the worker so that queries are lookups.

One-ring maxima are computed here at *every* stored scale, once, by one
compiled pass (hks.features.one_ring_maxima_all_scales): ~1.1 s for 100 scales
at 1e5 points on a busy 2-core machine, against ~2.4 s for 100 NumPy passes.
In exchange every ``GET .../maxima`` is a slice of a small array (~3 ms end
to end) instead of a 30 ms pass over the (n, k_nn) neighbour graph inside a
request handler.

Later features (persistence of maxima, segments) add a function here that
returns more arrays for the store; the service reads them by name.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from hks.errors import HKSError
from hks.features import one_ring_maxima_all_scales
from jobs.store import Artifact

log = logging.getLogger(__name__)


def one_ring_all_scales(signature: np.ndarray, neighbors: np.ndarray) -> dict[str, np.ndarray]:
    """One-ring maxima of each column of ``signature``, as a ragged pair of arrays.

    Parameters
    ----------
    signature : ndarray of shape (n_points, n_times)
        Best in Fortran order (each column contiguous).
    neighbors : ndarray of shape (n_points, k_nn)

    Returns
    -------
    dict with ``Artifact.ONE_RING_INDEX`` (all maxima, scale by scale, each
    scale's by decreasing value) and ``Artifact.ONE_RING_OFFSETS`` of shape
    (n_times + 1,).
    """
    index, offsets = one_ring_maxima_all_scales(signature, neighbors)
    return {Artifact.ONE_RING_INDEX: index, Artifact.ONE_RING_OFFSETS: offsets}


# --- shape analysis (issue 4): everything the analysis queries read -------------------
#
# Measured on a busy 2-core machine (cube of 1e4 points with 1 % noise, 100
# eigenpairs, 100 scales): a persistence diagram of the smoothed HKS costs ~9 ms at
# 1e4 points and ~0.1 s at 1e5, tracking as much again, and refining a maximum
# ~3 ms; all 100 scales came to 3-6 s at 1e4 points (16 s for the refinement alone
# with the machine loaded) and ~25 s at 1e5.  So diagrams, tracks and refined
# positions are computed at every stored scale only while n_points * n_scales <=
# PERSISTENCE_BUDGET (the small clouds), else at PERSISTENCE_SCALES evenly spaced
# columns (the times are log-spaced, so evenly in log t), always including the
# default "large t" column.  A query at another scale is answered at the nearest
# column that has a diagram, and says which it used.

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
#: above this many points the feature set for partial matching is not computed
#: (such clouds answer 409 to partial matching): the core's ``features_of``, with
#: its Chebyshev small-time HKS, takes ~1 s at 1e4 points, 5 s at 4e4 and 20 s at
#: 1e5 on the 2-core machine (it was 1-3 min at 1e5 with expm_multiply).
FEATURE_SET_MAX_POINTS = 120_000

PERSISTENT_DTYPE = np.dtype(
    [
        ("point", "<i8"),
        ("value", "<f8"),  # the unsmoothed HKS at the sample
        ("persistence", "<f8"),  # of the smoothed HKS, inf for the global maximum
        ("relative", "<f8"),  # persistence / value range
        ("position", "<f8", (3,)),  # refined (analysed frame); the sample when not refined
        ("snap", "<i8"),  # hks.persistence.SNAP_KINDS[snap + 1]
        ("t_first", "<f8"),  # scale range of its track; nan when not tracked
        ("t_last", "<f8"),
    ]
)

SEGMENT_DTYPE = np.dtype(
    [
        ("label", "<i8"),
        ("seed_point", "<i8"),
        ("size", "<i8"),
        ("area", "<f8"),
        ("persistence", "<f8"),
        ("birth", "<f8"),
    ]
)


def persistence_columns(n_points: int, times: np.ndarray) -> np.ndarray:
    """Signature columns that get a persistence diagram (ascending, default column in)."""
    from hks.persistence import scale_of

    n_times = int(np.asarray(times).shape[0])
    if n_times == 0:
        return np.zeros(0, dtype=np.int64)
    default = scale_of(times)
    if n_points * n_times <= PERSISTENCE_BUDGET or n_times <= PERSISTENCE_SCALES:
        return np.arange(n_times, dtype=np.int64)
    cols = np.round(np.linspace(0, n_times - 1, PERSISTENCE_SCALES)).astype(np.int64)
    return np.unique(np.concatenate([cols, [default]]))


def feature_set_record(fs: Any) -> np.ndarray:
    """A ``hks.matching.FeatureSet`` as one uint8 array (an .npz of its fields).

    Generic over the dataclass's fields, so fields the core adds later (with
    defaults) are stored and read back without a change here.
    """
    buf = io.BytesIO()
    fields = {f.name: np.asarray(getattr(fs, f.name)) for f in dataclasses.fields(fs)}
    np.savez(buf, **fields)  # type: ignore[arg-type]
    return np.frombuffer(buf.getvalue(), dtype=np.uint8)


def feature_set_from_record(blob: np.ndarray) -> Any:
    """Inverse of :func:`feature_set_record` (the service reads feature sets with it).

    Fields the stored set lacks take the dataclass's defaults; stored fields the
    dataclass no longer has are ignored.
    """
    from hks.matching import FeatureSet

    with np.load(io.BytesIO(np.asarray(blob, dtype=np.uint8).tobytes()), allow_pickle=False) as z:
        stored = {k: z[k] for k in z.files}
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(FeatureSet):
        if f.name in stored:
            v = stored[f.name]
            kwargs[f.name] = v.item() if v.ndim == 0 else v
    return FeatureSet(**kwargs)


#: what a derived result may raise without failing the job: it is stored as
#: unavailable with the reason (timeouts and MemoryError still propagate)
DERIVED_ERRORS: tuple[type[BaseException], ...] = (
    HKSError,
    ArithmeticError,
    ValueError,
    IndexError,
    RuntimeError,
    np.linalg.LinAlgError,
)


def unavailable_record(reasons: dict[str, str]) -> np.ndarray:
    """``{artefact name: reason}`` as the uint8 JSON blob stored as ``Artifact.UNAVAILABLE``."""
    return np.frombuffer(json.dumps(reasons, sort_keys=True).encode(), dtype=np.uint8)


def unavailable_from_record(blob: np.ndarray) -> dict[str, str]:
    """Inverse of :func:`unavailable_record`."""
    out = json.loads(np.asarray(blob, dtype=np.uint8).tobytes().decode())
    return {str(k): str(v) for k, v in out.items()}


@dataclass
class AnalysisFeatures:
    """What :func:`analysis_features` computed: arrays for the store, JSON for Redis."""

    arrays: dict[str, np.ndarray]
    descriptor: dict[str, Any] | None  # GlobalDescriptor.as_dict(), None if not computable
    summary: dict[str, Any]  # small facts for the cloud summary's ``extra``


def analysis_features(result: Any, signature: np.ndarray) -> AnalysisFeatures:
    """Persistent maxima, tracks, default segmentation, feature set and descriptor.

    ``result`` is the core's ``AnalysisResult``; ``signature`` its HKS in Fortran
    order.  Each of the four derived results is computed on its own: one that
    cannot be computed (a spectrum too short for the global descriptor, a
    fragment too small for features, a numerical failure) is left out, its
    reason stored in ``Artifact.UNAVAILABLE`` (the service answers 409
    ``result-unavailable`` with it) and in ``summary["unavailable"]``, and noted
    in ``summary["feature_warnings"]``; it never fails the job.  BLAS runs
    single-threaded (hks.determinism): the same cloud gives the same bits.
    """
    from hks.determinism import deterministic_blas

    with deterministic_blas():
        return _analysis_features(result, signature)


def _analysis_features(result: Any, signature: np.ndarray) -> AnalysisFeatures:
    from hks.persistence import scale_of, smooth_on_graph, symmetric_graph

    timings: dict[str, float] = {}
    warnings: list[str] = []
    unavailable: dict[str, str] = {}
    arrays: dict[str, np.ndarray] = {}
    t0 = time.perf_counter()
    pts = np.asarray(result.cloud.points, dtype=np.float64)
    mass = np.asarray(result.mass, dtype=np.float64)
    times = np.asarray(result.times, dtype=np.float64)
    n = signature.shape[0]
    g = symmetric_graph(result.neighbors)
    default_col = scale_of(times)

    def derived(name: str, artefacts: tuple[str, ...], compute: Any) -> Any:
        t = time.perf_counter()
        try:
            return compute()
        except DERIVED_ERRORS as e:
            detail = e.detail if isinstance(e, HKSError) else f"{type(e).__name__}: {e}"
            reason = f"the {name} could not be computed for this cloud: {detail}"
            warnings.append(reason)
            for a in artefacts:
                unavailable[a] = reason
            log.warning("derived result unavailable: %s", reason, exc_info=True)
            return None
        finally:
            timings[f"{name.replace(' ', '_')}_s"] = time.perf_counter() - t

    diagrams = derived(
        "persistence diagrams",
        (Artifact.PERSISTENT_SCALES, Artifact.PERSISTENT_OFFSETS, Artifact.PERSISTENT),
        lambda: _diagrams(signature, g, pts, mass, times, default_col, timings),
    )
    cols = np.zeros(0, dtype=np.int64)
    if diagrams is not None:
        cols = diagrams[Artifact.PERSISTENT_SCALES]
        arrays.update(diagrams)

    def segmentation() -> tuple[dict[str, np.ndarray], Any]:
        from hks.segmentation import segment

        seg_field = smooth_on_graph(
            signature[:, default_col], g, steps=SMOOTHING_STEPS, weights=mass
        )
        seg = segment(seg_field, g, mass=mass)
        segments = np.zeros(len(seg.segments), dtype=SEGMENT_DTYPE)
        for i, sg in enumerate(seg.segments):
            segments[i] = (sg.label, sg.seed_point, sg.size, sg.area, sg.persistence, sg.birth)
        return {
            Artifact.SEGMENT_FIELD: np.asarray(seg_field, dtype=np.float64),
            Artifact.SEGMENT_LABELS: np.asarray(seg.labels, dtype=np.int64),
            Artifact.SEGMENTS: segments,
        }, seg

    seg_out = derived(
        "segmentation",
        (Artifact.SEGMENT_FIELD, Artifact.SEGMENT_LABELS, Artifact.SEGMENTS),
        segmentation,
    )
    seg_summary: dict[str, Any] | None = None
    if seg_out is not None:
        arrays.update(seg_out[0])
        seg = seg_out[1]
        seg_summary = {
            "scale": int(default_col),
            "threshold": seg.threshold,
            "n_segments": seg.n_segments,
        }

    n_features = 0
    if n > FEATURE_SET_MAX_POINTS:
        reason = (
            f"no feature set for partial matching: the cloud has more than "
            f"{FEATURE_SET_MAX_POINTS} points"
        )
        warnings.append(reason)
        unavailable[Artifact.FEATURES] = reason
    else:

        def feature_set() -> Any:
            from hks.matching import features_of

            return features_of(result, operator=getattr(result, "operator", None))

        fs = derived("feature set", (Artifact.FEATURES,), feature_set)
        if fs is not None:
            arrays[Artifact.FEATURES] = feature_set_record(fs)
            n_features = len(fs)

    def descriptor_dict() -> dict[str, Any]:
        from hks.descriptors import descriptor_of

        d: dict[str, Any] = descriptor_of(result).as_dict()
        return d

    descriptor = derived("global descriptor", (), descriptor_dict)
    if descriptor is None:
        unavailable["descriptor"] = warnings[-1]
    if unavailable:
        arrays[Artifact.UNAVAILABLE] = unavailable_record(unavailable)
    timings["total_s"] = time.perf_counter() - t0
    summary = {
        "persistence_scales": len(cols),
        "segmentation": seg_summary,
        "n_features": n_features,
        "has_descriptor": descriptor is not None,
        "feature_timings": timings,
        "feature_warnings": warnings,
        "unavailable": unavailable,
    }
    return AnalysisFeatures(arrays=arrays, descriptor=descriptor, summary=summary)


def _diagrams(
    signature: np.ndarray,
    g: Any,
    pts: np.ndarray,
    mass: np.ndarray,
    times: np.ndarray,
    default_col: int,
    timings: dict[str, float],
) -> dict[str, np.ndarray]:
    """Persistence diagrams, tracks and refined maxima at the diagram columns."""
    from hks.persistence import (
        merge_sweep,
        persistence_diagram,
        refine_maxima,
        smooth_on_graph,
        track_maxima,
    )

    t0 = time.perf_counter()
    n = signature.shape[0]
    cols = persistence_columns(n, times)
    smoothed = np.asfortranarray(
        smooth_on_graph(signature[:, cols], g, steps=SMOOTHING_STEPS, weights=mass)
    )
    timings["smooth_s"] = time.perf_counter() - t0

    # tracks over the diagram columns: (column position, point) -> scale range
    t1 = time.perf_counter()
    ranges: dict[tuple[int, int], tuple[float, float]] = {}
    for tr in track_maxima(smoothed, g, min_persistence=TRACK_MIN_RELATIVE):
        span = (float(times[cols[tr.first_scale]]), float(times[cols[tr.last_scale]]))
        for s, x in zip(tr.scales.tolist(), tr.points.tolist(), strict=True):
            ranges.setdefault((int(s), int(x)), span)
    timings["track_s"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    blocks: list[np.ndarray] = []
    refine_s = 0.0
    refine_at = set(
        np.round(np.linspace(0, len(cols) - 1, min(REFINE_SCALES, len(cols)))).astype(int).tolist()
    ) | set(np.flatnonzero(cols == default_col).tolist())
    for s, c in enumerate(cols.tolist()):
        field = smoothed[:, s]
        dg = persistence_diagram(field, g)
        rows = np.zeros(len(dg), dtype=PERSISTENT_DTYPE)
        rows["point"] = dg.maxima
        rows["value"] = signature[dg.maxima, c]
        rows["persistence"] = dg.persistence
        rows["relative"] = dg.relative_persistence
        rows["position"] = pts[dg.maxima]
        rows["snap"] = -1
        rows["t_first"] = np.nan
        rows["t_last"] = np.nan
        for i, x in enumerate(dg.maxima.tolist()):
            found = ranges.get((s, int(x)))
            if found is not None:
                rows["t_first"][i], rows["t_last"][i] = found
        n_ref = min(
            REFINE_MAX, int(np.count_nonzero(dg.relative_persistence >= REFINE_MIN_RELATIVE))
        )
        if n_ref and s in refine_at:
            tr0 = time.perf_counter()
            finite = dg.persistence[:n_ref][np.isfinite(dg.persistence[:n_ref])]
            tau = max(float(finite.min()) if finite.size else np.inf, np.finfo(np.float64).tiny)
            roots, _, _ = merge_sweep(field, g, tau=tau)
            pos, snap = refine_maxima(
                pts, np.asarray(signature[:, c]), dg.maxima[:n_ref], labels=roots, mass=mass
            )
            rows["position"][:n_ref] = pos
            rows["snap"][:n_ref] = snap
            refine_s += time.perf_counter() - tr0
        blocks.append(rows)
    offsets = np.zeros(len(blocks) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([b.shape[0] for b in blocks])
    persistent = np.concatenate(blocks) if blocks else np.zeros(0, dtype=PERSISTENT_DTYPE)
    timings["diagrams_only_s"] = time.perf_counter() - t2 - refine_s
    timings["refine_s"] = refine_s
    return {
        Artifact.PERSISTENT_SCALES: cols.astype(np.int64),
        Artifact.PERSISTENT_OFFSETS: offsets,
        Artifact.PERSISTENT: persistent,
    }
