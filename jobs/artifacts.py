"""The contract between the worker, which writes a cloud's results, and the service,
which reads them: the job function's name, the artefact names and dtypes, the
feature-set codec and the typed analysis summary.

Neither side imports the other: both import this module (and the core ``hks``,
whose versioned :class:`~hks.feature_sets.FeatureSet` codec stores feature sets).

The job function
    RQ resolves a job's function by its dotted path inside the worker.  The
    service enqueues :data:`ANALYSIS_TASK` through ``jobs.queue``; ``worker.main``
    checks at start-up that the path names its ``worker.tasks.run_analysis`` (so a
    renamed function fails the worker's start, not every job).  The string is the
    only mention of the worker below it.
The arrays
    :class:`Artifact` names every stored array (a ``.npy`` file of that stem);
    :data:`PERSISTENT_DTYPE` and :data:`SEGMENT_DTYPE` are the rows of the shape
    analysis; :func:`shape_analysis_arrays` turns the core's
    :class:`~hks.shape_analysis.ShapeAnalysis` into them;
    :func:`decode_part_index` reads the stored part-index entry.
The summary
    :class:`AnalysisSummary` is what the cloud's summary holds under
    ``extra.analysis`` (JSON in Redis): written by the worker, read by the service
    with :meth:`AnalysisSummary.of`.
"""

from __future__ import annotations

import io
import json
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING, Any

import numpy as np

from hks.errors import HKSError
from hks.feature_sets import FeatureSet

if TYPE_CHECKING:  # read by attribute only: the queue and the API need not import it
    from hks.part_index import IndexEntry
    from hks.shape_analysis import MaximaAtScale, ShapeAnalysis

#: dotted path of the analysis job function (``worker.tasks.run_analysis``), which RQ
#: imports inside the worker; ``worker.main`` refuses to start if it moved
ANALYSIS_TASK = "worker.tasks.run_analysis"


class Artifact(StrEnum):
    """Names of the stored arrays (file stem = value)."""

    POINTS = "points"  # (n, 3) float64, centred (add offset for input coordinates)
    INPUT_INDEX = "input_index"  # (n,) int64, row of each point in the uploaded file
    # (n_input,) int64: for every row of the uploaded file, the analysed point that
    # represents it (itself, or the nearest kept point if it was dropped/thinned)
    INPUT_MAP = "input_map"
    EIGENVALUES = "eigenvalues"  # (k,) float64
    EIGENVECTORS = "eigenvectors"  # (n, k) float64, M-orthonormal
    MASS = "mass"  # (n,) float64, per-point area
    TIMES = "times"  # (T,) float64
    # (n, T) float64 stored in Fortran order: one scale (a column) is contiguous,
    # which is what every per-scale query and maxima lookup reads
    SIGNATURE = "signature"
    NEIGHBORS = "neighbors"  # (n, k_nn) int64, the graph one-ring maxima are taken over
    # one-ring maxima at every stored scale, ragged: indices of scale j are
    # ONE_RING_INDEX[ONE_RING_OFFSETS[j]:ONE_RING_OFFSETS[j+1]], by decreasing value
    ONE_RING_INDEX = "maxima_one_ring_index"
    ONE_RING_OFFSETS = "maxima_one_ring_offsets"
    # shape analysis (the dtypes below): persistent maxima of
    # the smoothed HKS at the columns PERSISTENT_SCALES, ragged like the one-ring ones
    PERSISTENT_SCALES = "maxima_persistent_scales"
    PERSISTENT_OFFSETS = "maxima_persistent_offsets"
    PERSISTENT = "maxima_persistent"  # PERSISTENT_DTYPE rows
    SEGMENT_FIELD = "segment_field"  # (n,) the smoothed column the segmentation cuts
    SEGMENT_LABELS = "segment_labels"  # (n,) int64, default segmentation
    SEGMENTS = "segments"  # one SEGMENT_DTYPE row per segment
    # hks.feature_sets.FeatureSet: uint8 bytes of an .npz of its versioned arrays
    FEATURES = "features"
    # (n, 3) float32 unit normals, oriented outwards (hks.normals.oriented_normals):
    # the shading of pictures and the sign of deviations from this cloud
    NORMALS = "normals"
    # the triangles of a mesh upload, (f, 3) int64 indexing POINTS (a mesh is analysed
    # on its own, refined vertices): the exact reference surface of inspection
    # (service/comparisons.py); absent for point clouds
    MESH_FACES = "mesh_faces"
    # hks.part_index.IndexEntry of the cloud (partial matching's index entry): one
    # structured row, IndexEntry.as_record (versioned by the core); read by the API's
    # library cache instead of making the entry on the first partial query
    PART_INDEX = "part_index"
    # uint8 bytes of a JSON object: artefact name -> why that derived result could
    # not be computed (the job succeeded without it; the service answers 409 with it)
    UNAVAILABLE = "unavailable"


#: the artefacts of each derived result of the shape analysis
#: (``hks.shape_analysis.ShapeAnalysis.unavailable`` names them by these keys)
DERIVED_ARTIFACTS: dict[str, tuple[str, ...]] = {
    "diagrams": (Artifact.PERSISTENT_SCALES, Artifact.PERSISTENT_OFFSETS, Artifact.PERSISTENT),
    "segmentation": (Artifact.SEGMENT_FIELD, Artifact.SEGMENT_LABELS, Artifact.SEGMENTS),
    "feature_set": (Artifact.FEATURES,),
    "part_index": (Artifact.PART_INDEX,),  # made by the worker from the feature set
    "descriptor": (),  # published to the library, not stored: its key is "descriptor"
}


def encode_unavailable(reasons: dict[str, str]) -> np.ndarray:
    """``{artefact name: reason}`` as the uint8 JSON blob stored as ``Artifact.UNAVAILABLE``."""
    return np.frombuffer(json.dumps(reasons, sort_keys=True).encode(), dtype=np.uint8)


def decode_unavailable(blob: np.ndarray) -> dict[str, str]:
    """Inverse of :func:`encode_unavailable`."""
    out = json.loads(np.asarray(blob, dtype=np.uint8).tobytes().decode())
    return {str(k): str(v) for k, v in out.items()} if isinstance(out, dict) else {}


PERSISTENT_DTYPE = np.dtype(
    [
        ("point", "<i8"),
        ("value", "<f8"),  # the unsmoothed HKS at the sample
        ("persistence", "<f8"),  # of the smoothed HKS, inf for the global maximum
        ("relative", "<f8"),  # persistence / value range
        ("position", "<f8", (3,)),  # refined (analysed frame); the sample when not refined
        ("snap", "<i8"),  # hks.refinement.SNAP_KINDS[snap + 1]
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


def persistent_rows(maxima: MaximaAtScale) -> np.ndarray:
    """The maxima of one scale as :data:`PERSISTENT_DTYPE` rows (same order)."""
    rows = np.zeros(len(maxima), dtype=PERSISTENT_DTYPE)
    rows["point"] = maxima.point_index
    rows["value"] = maxima.value
    rows["persistence"] = maxima.persistence
    rows["relative"] = maxima.relative_persistence
    rows["position"] = maxima.position
    rows["snap"] = maxima.snap
    rows["t_first"] = maxima.scale_range[:, 0]
    rows["t_last"] = maxima.scale_range[:, 1]
    return rows


def encode_feature_set(fs: FeatureSet) -> np.ndarray:
    """A feature set as one uint8 array: an ``.npz`` of :meth:`FeatureSet.as_arrays`
    (versioned by the core)."""
    buf = io.BytesIO()
    np.savez(buf, **fs.as_arrays())  # type: ignore[arg-type]
    return np.frombuffer(buf.getvalue(), dtype=np.uint8)


def decode_feature_set(blob: np.ndarray) -> FeatureSet | None:
    """Inverse of :func:`encode_feature_set`; ``None`` for a set another version of
    the core wrote (or that is unreadable): the cloud has no usable feature set."""
    try:
        with np.load(
            io.BytesIO(np.asarray(blob, dtype=np.uint8).tobytes()), allow_pickle=False
        ) as z:
            return FeatureSet.from_arrays({k: z[k] for k in z.files})
    except (HKSError, KeyError, ValueError, OSError):
        return None


def decode_part_index(rec: np.ndarray) -> IndexEntry | None:
    """The stored ``Artifact.PART_INDEX`` as an entry (:meth:`IndexEntry.as_record`
    wrote it); ``None`` for one another version of the core wrote (or unreadable):
    the reader makes the entry itself."""
    from hks.part_index import IndexEntry  # here: the queue need not import scipy's trees

    try:
        return IndexEntry.from_record(np.asarray(rec))
    except (HKSError, KeyError, ValueError, IndexError):
        return None


def shape_analysis_arrays(sa: ShapeAnalysis) -> dict[str, np.ndarray]:
    """The arrays of a shape analysis, by artefact name, as the service reads them.

    A derived result the core could not compute has no arrays; its reason is
    stored under each of its artefact names in ``Artifact.UNAVAILABLE``.
    """
    arrays: dict[str, np.ndarray] = {
        Artifact.ONE_RING_INDEX: sa.one_ring_index,
        Artifact.ONE_RING_OFFSETS: sa.one_ring_offsets,
    }
    if "diagrams" not in sa.unavailable:
        blocks = [persistent_rows(m) for m in sa.persistent]
        offsets = np.zeros(len(blocks) + 1, dtype=np.int64)
        offsets[1:] = np.cumsum([b.shape[0] for b in blocks])
        arrays[Artifact.PERSISTENT_SCALES] = sa.persistence_scales.astype(np.int64)
        arrays[Artifact.PERSISTENT_OFFSETS] = offsets
        arrays[Artifact.PERSISTENT] = (
            np.concatenate(blocks) if blocks else np.zeros(0, dtype=PERSISTENT_DTYPE)
        )
    if sa.segmentation is not None:
        seg = sa.segmentation.segmentation
        segments = np.zeros(len(seg.segments), dtype=SEGMENT_DTYPE)
        for i, sg in enumerate(seg.segments):
            segments[i] = (sg.label, sg.seed_point, sg.size, sg.area, sg.persistence, sg.birth)
        arrays[Artifact.SEGMENT_FIELD] = np.asarray(sa.segmentation.field, dtype=np.float64)
        arrays[Artifact.SEGMENT_LABELS] = np.asarray(seg.labels, dtype=np.int64)
        arrays[Artifact.SEGMENTS] = segments
    if sa.feature_set is not None:
        arrays[Artifact.FEATURES] = encode_feature_set(sa.feature_set)
    reasons: dict[str, str] = {}
    for kind, reason in sa.unavailable.items():
        for name in DERIVED_ARTIFACTS.get(kind, ()):
            reasons[str(name)] = reason
        if kind == "descriptor":
            reasons["descriptor"] = reason
    if reasons:
        arrays[Artifact.UNAVAILABLE] = encode_unavailable(reasons)
    return arrays


@dataclass(frozen=True)
class SegmentationSummary:
    """The precomputed segmentation: its signature column, ToMATo threshold, size."""

    scale: int
    threshold: float
    n_segments: int


@dataclass(frozen=True)
class AnalysisSummary:
    """Small facts of the shape analysis, stored in the cloud summary's ``extra.analysis``."""

    persistence_scales: int
    segmentation: SegmentationSummary | None
    n_features: int
    has_descriptor: bool
    feature_timings: dict[str, float] = field(default_factory=dict)
    feature_warnings: list[str] = field(default_factory=list)
    #: derived result ("diagrams", "segmentation", "feature_set", "descriptor", and
    #: the worker's "part_index") -> why it could not be computed
    unavailable: dict[str, str] = field(default_factory=dict)

    #: where it lives in the cloud summary
    KEY = "analysis"

    @classmethod
    def of_analysis(cls, sa: ShapeAnalysis) -> AnalysisSummary:
        seg = sa.segmentation
        return cls(
            persistence_scales=int(sa.persistence_scales.shape[0]),
            segmentation=SegmentationSummary(
                scale=int(seg.scale),
                threshold=float(seg.segmentation.threshold),
                n_segments=int(seg.segmentation.n_segments),
            )
            if seg is not None
            else None,
            n_features=len(sa.feature_set) if sa.feature_set is not None else 0,
            has_descriptor=sa.descriptor is not None,
            feature_timings=dict(sa.timings),
            feature_warnings=list(sa.warnings),
            unavailable=dict(sa.unavailable),
        )

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def of(cls, summary: dict[str, Any] | None) -> AnalysisSummary | None:
        """The analysis summary of a cloud's summary; ``None`` for a cloud analysed
        before this server computed it (or not analysed yet)."""
        d = ((summary or {}).get("extra") or {}).get(cls.KEY)
        if not isinstance(d, dict):
            return None
        seg = d.get("segmentation")
        return cls(
            persistence_scales=int(d.get("persistence_scales", 0)),
            segmentation=SegmentationSummary(
                scale=int(seg["scale"]),
                threshold=float(seg["threshold"]),
                n_segments=int(seg["n_segments"]),
            )
            if isinstance(seg, dict)
            else None,
            n_features=int(d.get("n_features", 0)),
            has_descriptor=bool(d.get("has_descriptor", False)),
            feature_timings=dict(d.get("feature_timings") or {}),
            feature_warnings=list(d.get("feature_warnings") or []),
            unavailable={str(k): str(v) for k, v in (d.get("unavailable") or {}).items()},
        )
