"""Shape analysis queries: persistent maxima, highlights, similar / similarity,
segments, embedding, labels and classification.

Everything that costs more than a few milliseconds is precomputed by the
worker (``worker/features.py``): persistence diagrams with refined positions
and scale ranges, the default segmentation, the feature set for partial
matching and the global descriptor.  The descriptors live in Redis
(``jobs/library.py``); each API process keeps them as a matrix
(:class:`LibraryCache`) and checks one version counter per request, so
``similar`` over 1,000 clouds is a matrix-vector product.
"""

from __future__ import annotations

import json
import math
import threading
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
import orjson
from fastapi import APIRouter, Query, Request, Response

from api_schemas.analysis import (
    MAX_LABEL_LENGTH,
    MAX_LABELS,
    Classification,
    CloudLabels,
    Correspondence,
    EmbeddedCloud,
    Embedding,
    EmbeddingMethod,
    Highlights,
    LabelsUpdate,
    MatchMode,
    MaximaCut,
    Neighbor,
    SegmentInfo,
    Segments,
    Similar,
    Similarity,
    SimilarityRequest,
    SimilarResult,
)
from api_schemas.results import Maxima, MaximaKind, Maximum
from hks.descriptors import (
    DESCRIPTOR_VERSION,
    DescriptorParams,
    GlobalDescriptor,
    descriptor_distance,
)
from hks.embedding import embed, knn_predict
from hks.errors import HKSError
from hks.matching import (
    FeatureSet,
    match_features,
    rank_partial,
    register,
    sample_correspondences,
)
from hks.persistence import SNAP_KINDS, largest_gap_count, scale_of
from hks.segmentation import segment
from jobs import library
from jobs.errors import ArtifactMissing, CloudNotFound
from jobs.records import CloudRecord
from jobs.store import Artifact, ArtifactStore
from worker.features import feature_set_from_record, unavailable_from_record

from ..errors import InvalidInput, ResultUnavailable, responses
from ..state import AppState, State
from ..views import get_cloud, ready_cloud
from .results import nearest_scales, resolve_scale

router = APIRouter(prefix="/v1/clouds", tags=["analysis"])
root_router = APIRouter(prefix="/v1", tags=["analysis"])

JSON = "application/json"


def _json(body: Any) -> Response:
    """orjson straight to bytes: label arrays of 1e5 points would be slow through pydantic."""
    return Response(orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY), media_type=JSON)


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _offset(rec: CloudRecord) -> np.ndarray:
    return np.asarray((rec.summary or {}).get("offset", [0.0, 0.0, 0.0]), dtype=np.float64)


def _analysis_summary(rec: CloudRecord) -> dict[str, Any]:
    return dict(((rec.summary or {}).get("extra") or {}).get("analysis") or {})


def _open(store: ArtifactStore, cloud_id: str, name: str, what: str) -> np.ndarray:
    try:
        return store.open_array(cloud_id, name)
    except ArtifactMissing:
        reason = unavailable_reason(store, cloud_id, name)
        if reason is not None:  # the worker could not compute it, and said why
            raise ResultUnavailable(
                f"Cloud {cloud_id!r} has no {what}: {reason.rstrip('.')}."
            ) from None
        raise ResultUnavailable(
            f"Cloud {cloud_id!r} has no {what}: see extra.analysis.feature_warnings of "
            "the cloud (too large for it), or it was analysed before this server computed it."
        ) from None


def unavailable_reason(store: ArtifactStore, cloud_id: str, name: str) -> str | None:
    """Why the worker stored no ``name`` for this cloud (None: it did not say)."""
    try:
        blob = store.open_array(cloud_id, Artifact.UNAVAILABLE)
    except ArtifactMissing:
        return None
    return unavailable_from_record(blob).get(str(name))


# --- labels -------------------------------------------------------------------------


def parse_labels(raw: str | None) -> list[str] | None:
    """The ``labels`` form field of an upload: a JSON list of strings (422 otherwise)."""
    if raw is None or raw == "":
        return None
    try:
        value = json.loads(raw)
    except ValueError:
        raise InvalidInput("labels must be a JSON list of strings.") from None
    if not isinstance(value, list) or not all(isinstance(x, str) for x in value):
        raise InvalidInput("labels must be a JSON list of strings.")
    return clean_labels(value)


def clean_labels(labels: list[str]) -> list[str]:
    out: list[str] = []
    for lab in labels:
        s = lab.strip()
        if not s or len(s) > MAX_LABEL_LENGTH:
            raise InvalidInput(f"Each label must have 1 to {MAX_LABEL_LENGTH} characters.")
        if s not in out:
            out.append(s)
    if len(out) > MAX_LABELS:
        raise InvalidInput(f"At most {MAX_LABELS} labels.")
    return out


@router.patch("/{cloud_id}", response_model=CloudLabels, responses=responses(404, 422))
def patch_cloud(cloud_id: str, body: LabelsUpdate, state: State) -> CloudLabels:
    """Set a cloud's labels (replacing them; ``[]`` clears them).  Any job status."""
    get_cloud(state, cloud_id)
    labels = clean_labels(body.labels)
    if not library.set_labels(state.redis, cloud_id, labels):
        raise CloudNotFound(cloud_id)
    return CloudLabels(cloud_id=cloud_id, labels=labels)


@router.get("/{cloud_id}/labels", response_model=CloudLabels, responses=responses(404))
def get_labels(cloud_id: str, state: State) -> CloudLabels:
    get_cloud(state, cloud_id)
    return CloudLabels(cloud_id=cloud_id, labels=library.get_labels(state.redis, cloud_id))


# --- the library cache --------------------------------------------------------------


# models registered for a partial query (the rest are ranked by descriptor distance)
PARTIAL_SHORTLIST = 16


@dataclass
class Snapshot:
    """The library at one version: descriptor matrices and what ranks need to name rows."""

    version: int
    ids: list[str]
    index: dict[str, int]
    names: list[str | None]
    labels: dict[str, list[str]]
    descriptors: list[GlobalDescriptor]
    matrices: dict[bool, np.ndarray]  # scale_invariant -> (n, d)
    derived: dict[tuple[Any, ...], Any] = field(default_factory=dict)  # embeddings


@dataclass(frozen=True)
class _Entry:
    raw: bytes
    name: str | None
    descriptor: GlobalDescriptor
    vector: np.ndarray
    vector_si: np.ndarray


class LibraryCache:
    """Per API process: the library as matrices, rebuilt when the Redis version moves.

    A rebuild (after any add, delete or label change) reads the whole hash (~3 kB
    of JSON a cloud) but parses only the entries that changed; any other request
    costs one ``GET`` of the version.  Feature sets for partial
    matching are read from the store on first use and kept while their cloud is in
    the library.
    """

    def __init__(self) -> None:
        self._snap: Snapshot | None = None
        self._lock = threading.Lock()
        self._features: dict[str, FeatureSet] = {}
        # cloud id -> (raw entry, name, descriptor, vector, scale-invariant vector):
        # a rebuild parses only new or changed entries
        self._parsed: dict[str, _Entry] = {}

    def snapshot(self, state: AppState) -> Snapshot:
        v = library.version(state.redis)
        snap = self._snap
        if snap is not None and snap.version == v:
            return snap
        with self._lock:
            if self._snap is not None and self._snap.version == v:
                return self._snap
            snap = self._build(library.load(state.redis))
            self._snap = snap
            self._features = {k: f for k, f in self._features.items() if k in snap.index}
            return snap

    def _build(self, data: library.LibraryData) -> Snapshot:
        want = DescriptorParams()
        parsed: dict[str, _Entry] = {}
        for cid, raw in data.entries.items():
            old = self._parsed.get(cid)
            if old is not None and old.raw == raw:
                parsed[cid] = old
                continue
            try:
                entry = library.parse_entry(raw)
                d = GlobalDescriptor.from_dict(entry["descriptor"])
            except (KeyError, TypeError, ValueError):
                continue
            if d.params != want or d.version != DESCRIPTOR_VERSION:
                continue  # made by another version of the server: not comparable
            parsed[cid] = _Entry(
                raw, entry.get("name"), d, d.vector(), d.vector(scale_invariant=True)
            )
        self._parsed = parsed
        ids = sorted(parsed)
        rows = [parsed[c] for c in ids]
        mats = {
            si: np.vstack([r.vector_si if si else r.vector for r in rows])
            if rows
            else np.zeros((0, 0))
            for si in (False, True)
        }
        return Snapshot(
            version=data.version,
            ids=ids,
            index={c: i for i, c in enumerate(ids)},
            names=[r.name for r in rows],
            labels=data.labels,
            descriptors=[r.descriptor for r in rows],
            matrices=mats,
        )

    def features(self, store: ArtifactStore, cloud_id: str) -> FeatureSet:
        fs = self._features.get(cloud_id)
        if fs is None:
            fs = load_features(store, cloud_id)
            self._features[cloud_id] = fs
        return fs


def load_features(store: ArtifactStore, cloud_id: str) -> FeatureSet:
    fs: FeatureSet = feature_set_from_record(
        _open(store, cloud_id, Artifact.FEATURES, "feature set")
    )
    return fs


def get_library(request: Request) -> LibraryCache:
    lib: LibraryCache | None = getattr(request.app.state, "hks_library", None)
    if lib is None:
        lib = LibraryCache()
        request.app.state.hks_library = lib
    return lib


def _distances(snap: Snapshot, scale_invariant: bool, i: int) -> np.ndarray:
    """Descriptor distance from row ``i`` to every row: one matrix-vector product."""
    L = snap.matrices[scale_invariant]
    key = ("sqnorms", scale_invariant)
    sq = snap.derived.get(key)
    if sq is None:
        sq = snap.derived[key] = np.einsum("ij,ij->i", L, L)
    d2 = sq - 2.0 * (L @ L[i]) + sq[i]
    d2[i] = 0.0
    return np.sqrt(np.maximum(d2, 0.0))


def _nearest(
    snap: Snapshot, scale_invariant: bool, i: int, limit: int
) -> tuple[np.ndarray, np.ndarray]:
    """The ``limit`` rows nearest row ``i`` (itself excluded), nearest first, ties by row.

    Same order as ``hks.descriptors.rank_descriptors``, with a partial sort: ~0.1 ms
    for 1,000 clouds against ~1 ms for the full sort."""
    d = _distances(snap, scale_invariant, i)
    d[i] = np.inf
    k = min(limit, d.shape[0] - 1)
    if k <= 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    part = np.argpartition(d, k - 1)[:k] if k < d.shape[0] else np.arange(d.shape[0])
    # rows tied with the k-th distance outside the partition lose to lower indices
    # only in exact ties, which the lexsort below settles among the kept ones
    part = part[np.lexsort((part, d[part]))]
    return part.astype(np.int64), d[part]


def _first_label(labels: list[str] | None) -> str | None:
    return labels[0] if labels else None


def _row(state: AppState, snap: Snapshot, cloud_id: str) -> int:
    """The cloud's row in the library; 404 / 409 (not ready) / 409 (no descriptor)."""
    i = snap.index.get(cloud_id)
    if i is not None:
        return i
    ready_cloud(state, cloud_id)
    reason = unavailable_reason(state.store, cloud_id, "descriptor")
    if reason is not None:
        raise ResultUnavailable(
            f"Cloud {cloud_id!r} has no global descriptor: {reason.rstrip('.')}."
        )
    raise ResultUnavailable(
        f"Cloud {cloud_id!r} has no global descriptor: it needs at least "
        f"{DescriptorParams().n_eigenvalues + 1} eigenpairs (re-upload with more)."
    )


# --- maxima of kind persistent (called by routes/maxima.py) -------------------------


def persistent_maxima(
    state: AppState,
    rec: CloudRecord,
    *,
    scale: int | None,
    t: float | None,
    limit: int,
    min_persistence: float | None,
    relative: bool,
    cut: MaximaCut,
) -> Maxima:
    """Rows of the stored diagram nearest the asked scale, cut, best first."""
    cid = rec.cloud_id
    store = state.store
    times = np.asarray(store.open_array(cid, Artifact.TIMES))
    cols = np.asarray(_open(store, cid, Artifact.PERSISTENT_SCALES, "persistence diagrams"))
    offsets = store.open_array(cid, Artifact.PERSISTENT_OFFSETS)
    # default: large t, where the corners of a part stand out
    target = resolve_scale(times, scale, t, default=scale_of(times))
    s = int(np.argmin(np.abs(np.log(times[cols]) - math.log(times[target]))))
    rows = np.asarray(store.open_array(cid, Artifact.PERSISTENT)[offsets[s] : offsets[s + 1]])
    pers = rows["persistence"]
    if cut == MaximaCut.GAP:
        count = largest_gap_count(pers)
    elif min_persistence is not None:
        key = rows["relative"] if relative else pers
        count = int(np.count_nonzero(key >= min_persistence))
    else:
        count = rows.shape[0]
    rows = rows[: min(count, limit)]
    idx = rows["point"]
    offset = _offset(rec)
    xyz = np.asarray(store.open_array(cid, Artifact.POINTS)[idx]) + offset
    inputs = np.asarray(store.open_array(cid, Artifact.INPUT_INDEX)[idx])
    out: list[Maximum] = []
    for k, r in enumerate(rows):
        refined = int(r["snap"]) >= 0
        t0, t1 = float(r["t_first"]), float(r["t_last"])
        out.append(
            Maximum(
                point_index=int(r["point"]),
                input_index=int(inputs[k]),
                xyz=tuple(xyz[k].tolist()),
                value=float(r["value"]),
                persistence=_finite(float(r["persistence"])),
                relative_persistence=_finite(float(r["relative"])),
                refined_xyz=tuple((r["position"] + offset).tolist()) if refined else None,
                refinement=SNAP_KINDS[int(r["snap"]) + 1],
                scale_range=(t0, t1) if math.isfinite(t0) and math.isfinite(t1) else None,
            )
        )
    col = int(cols[s])
    return Maxima(t=float(times[col]), scale=col, kind=MaximaKind.PERSISTENT, maxima=out)


# --- highlights ---------------------------------------------------------------------


@router.get("/{cloud_id}/highlights", response_model=Highlights, responses=responses(404, 409, 422))
def get_highlights(
    cloud_id: str,
    state: State,
    t: Annotated[float | None, Query(gt=0, description="Time (default: large t).")] = None,
    scale: Annotated[int | None, Query(ge=0, description="Scale index instead of t.")] = None,
    quantile: Annotated[float, Query(gt=0, lt=1)] = 0.9,
    interpolate: Annotated[
        bool, Query(description="Interpolate between the two stored scales around t (log t).")
    ] = False,
) -> Response:
    """Points whose HKS at ``t`` is above its ``quantile`` over the cloud (Figure 1)."""
    rec = ready_cloud(state, cloud_id)
    times = np.asarray(state.store.open_array(cloud_id, Artifact.TIMES))
    sig = state.store.open_array(cloud_id, Artifact.SIGNATURE)
    if scale is not None and t is not None:
        raise InvalidInput("Give ?scale= or ?t=, not both.")
    if scale is not None and not 0 <= scale < len(times):
        raise InvalidInput(f"scale {scale} out of range 0..{len(times) - 1}.")
    logt = np.log(times)
    if t is None:
        col = scale if scale is not None else scale_of(times)
        used, values, t_used, interp = [col], np.asarray(sig[:, col]), float(times[col]), False
    elif interpolate and len(times) > 1 and logt[0] < math.log(t) < logt[-1]:
        j = int(np.searchsorted(logt, math.log(t))) - 1
        w = (math.log(t) - logt[j]) / (logt[j + 1] - logt[j])
        values = (1.0 - w) * np.asarray(sig[:, j]) + w * np.asarray(sig[:, j + 1])
        used, t_used, interp = [j, j + 1], float(t), True
    else:
        col = nearest_scales(times, [t])[0]
        used, values, t_used, interp = [col], np.asarray(sig[:, col]), float(times[col]), False
    thr = float(np.quantile(values, quantile))
    idx = np.flatnonzero(values > thr)
    idx = idx[np.lexsort((idx, -values[idx]))]
    xyz = np.asarray(state.store.open_array(cloud_id, Artifact.POINTS)[idx]) + _offset(rec)
    inputs = np.asarray(state.store.open_array(cloud_id, Artifact.INPUT_INDEX)[idx])
    body = Highlights(
        t=t_used,
        scales=used,
        interpolated=interp,
        quantile=quantile,
        threshold=thr,
        count=int(idx.size),
        points=[],
    ).model_dump()
    vals = values[idx]
    body["points"] = [
        {"point_index": int(i), "input_index": int(inputs[k]), "xyz": xyz[k], "value": vals[k]}
        for k, i in enumerate(idx.tolist())
    ]
    return _json(body)


# --- segments -----------------------------------------------------------------------


@router.get("/{cloud_id}/segments", response_model=Segments, responses=responses(404, 409, 422))
def get_segments(
    cloud_id: str,
    state: State,
    threshold: Annotated[
        float | None,
        Query(gt=0, description="ToMATo threshold on persistence (default: the largest gap)."),
    ] = None,
    relative: Annotated[
        bool, Query(description="Read threshold as a fraction of the HKS value range.")
    ] = False,
    n_segments: Annotated[int | None, Query(ge=1, le=10000)] = None,
) -> Response:
    """Persistence-based segmentation of the HKS at large t (Skraba et al. 2010).

    The default cut is precomputed; a custom ``threshold`` or ``n_segments`` runs
    the ToMATo sweep on request over the stored smoothed column and neighbour
    graph (~10 ms at 1e4 points, ~0.2 s at 1e5).
    """
    rec = ready_cloud(state, cloud_id)
    store = state.store
    info = _analysis_summary(rec).get("segmentation") or {}
    times = np.asarray(store.open_array(cloud_id, Artifact.TIMES))
    col = int(info.get("scale", scale_of(times)))
    if threshold is not None and n_segments is not None:
        raise InvalidInput("Give ?threshold= or ?n_segments=, not both.")
    if threshold is None and n_segments is None:
        labels = np.asarray(_open(store, cloud_id, Artifact.SEGMENT_LABELS, "segmentation"))
        segs = np.asarray(store.open_array(cloud_id, Artifact.SEGMENTS))
        rows = [
            (
                int(r["label"]),
                int(r["seed_point"]),
                int(r["size"]),
                float(r["area"]),
                float(r["persistence"]),
            )
            for r in segs
        ]
        tau, source = float(info.get("threshold", float("nan"))), "precomputed"
    else:
        fld = np.asarray(_open(store, cloud_id, Artifact.SEGMENT_FIELD, "segmentation"))
        nb = np.asarray(store.open_array(cloud_id, Artifact.NEIGHBORS))
        mass = np.asarray(store.open_array(cloud_id, Artifact.MASS))
        try:
            seg = segment(
                fld, nb, threshold=threshold, relative=relative, n_segments=n_segments, mass=mass
            )
        except HKSError as e:
            raise InvalidInput(str(e)) from None
        labels = seg.labels
        rows = [(s.label, s.seed_point, s.size, s.area, s.persistence) for s in seg.segments]
        tau, source = seg.threshold, "computed"
    seeds = np.asarray([r[1] for r in rows], dtype=np.int64)
    xyz = np.asarray(store.open_array(cloud_id, Artifact.POINTS)[seeds]) + _offset(rec)
    inputs = np.asarray(store.open_array(cloud_id, Artifact.INPUT_INDEX)[seeds])
    segments = [
        SegmentInfo(
            label=lab,
            size=size,
            seed_point=seed,
            seed_input_index=int(inputs[k]),
            seed_xyz=tuple(xyz[k].tolist()),
            area=area,
            persistence=_finite(p),
        ).model_dump()
        for k, (lab, seed, size, area, p) in enumerate(rows)
    ]
    return _json(
        {
            "t": float(times[col]),
            "scale": col,
            "threshold": tau,
            "source": source,
            "labels": np.ascontiguousarray(labels, dtype=np.int64),
            "segments": segments,
        }
    )


# --- similar ------------------------------------------------------------------------


@router.get("/{cloud_id}/similar", response_model=Similar, responses=responses(404, 409, 422))
def get_similar(
    cloud_id: str,
    request: Request,
    state: State,
    limit: Annotated[int, Query(ge=1, le=1000)] = 10,
    mode: MatchMode = MatchMode.GLOBAL,
    scale_invariant: Annotated[
        bool, Query(description="Ignore size (global mode): parts scanned in other units.")
    ] = False,
) -> Similar:
    """The library ranked by distance to this cloud, nearest first (itself excluded).

    ``global``: the stored global descriptors (one matrix product over the cached
    library).  ``partial``: the directed partial-matching distance from this
    cloud's features: the library is shortlisted by the pose-free feature-descriptor
    distance, and the ``PARTIAL_SHORTLIST`` nearest are registered rigidly (~50-100 ms
    each); the distance is the registration residual.
    """
    lib = get_library(request)
    snap = lib.snapshot(state)
    if mode == MatchMode.GLOBAL:
        i = _row(state, snap, cloud_id)
        order, dist = _nearest(snap, scale_invariant, i, limit)
        ranked = list(zip(order.tolist(), dist.tolist(), strict=True))
    else:
        if cloud_id not in snap.index:
            ready_cloud(state, cloud_id)
        q = lib.features(state.store, cloud_id)
        cand: list[int] = []
        feats: list[FeatureSet] = []
        for j, cid in enumerate(snap.ids):
            if cid == cloud_id:
                continue
            try:
                feats.append(lib.features(state.store, cid))
            except ResultUnavailable:
                continue
            cand.append(j)
        # registration costs ~50-100 ms a pair: only the PARTIAL_SHORTLIST models
        # nearest by the pose-free descriptor distance are registered
        order, dist = rank_partial(q, feats, shortlist=PARTIAL_SHORTLIST)
        ranked = [(cand[int(o)], float(d)) for o, d in zip(order, dist, strict=True)][:limit]
    n_lib = len(snap.ids) - (1 if cloud_id in snap.index else 0)
    return Similar(
        query=cloud_id,
        mode=mode,
        scale_invariant=scale_invariant,
        library_size=n_lib,
        results=[
            SimilarResult(
                cloud_id=snap.ids[j],
                name=snap.names[j],
                distance=float(d) if math.isfinite(d) else 1e300,
                labels=snap.labels.get(snap.ids[j], []),
            )
            for j, d in ranked
        ],
    )


# --- similarity of two clouds -------------------------------------------------------


def _corr_rows(
    state: AppState,
    a: CloudRecord,
    b: CloudRecord,
    ai: np.ndarray,
    bi: np.ndarray,
    score: np.ndarray,
) -> list[Correspondence]:
    pa = np.asarray(state.store.open_array(a.cloud_id, Artifact.POINTS)[ai]) + _offset(a)
    pb = np.asarray(state.store.open_array(b.cloud_id, Artifact.POINTS)[bi]) + _offset(b)
    ia = np.asarray(state.store.open_array(a.cloud_id, Artifact.INPUT_INDEX)[ai])
    ib = np.asarray(state.store.open_array(b.cloud_id, Artifact.INPUT_INDEX)[bi])
    return [
        Correspondence(
            a_index=int(ai[k]),
            b_index=int(bi[k]),
            score=float(score[k]),
            a_input_index=int(ia[k]),
            b_input_index=int(ib[k]),
            a_xyz=tuple(pa[k].tolist()),
            b_xyz=tuple(pb[k].tolist()),
        )
        for k in range(ai.shape[0])
    ]


@root_router.post("/similarity", response_model=Similarity, responses=responses(404, 409, 422))
def post_similarity(body: SimilarityRequest, request: Request, state: State) -> Similarity:
    """Distance of two clouds and correspondences between their feature points.

    ``global``: the descriptor distance, correspondences on all scales.
    ``partial``: ``a`` is a partial scan of ``b``: the residual of the rigid pose
    under which ``a`` lies on ``b`` (found through HKS feature matches), and the
    dense point pairs of that pose.
    """
    lib = get_library(request)
    ra, rb = ready_cloud(state, body.a), ready_cloud(state, body.b)
    fa, fb = lib.features(state.store, body.a), lib.features(state.store, body.b)
    if body.mode == MatchMode.GLOBAL:
        snap = lib.snapshot(state)
        da = snap.descriptors[_row(state, snap, body.a)]
        db = snap.descriptors[_row(state, snap, body.b)]
        distance: float | None = descriptor_distance(da, db, scale_invariant=body.scale_invariant)
        corr = match_features(fa, fb, scales="both")
    else:
        # the pose under which the scan a lies on b: its residual is the distance,
        # and its dense sample pairs are the correspondences
        reg = register(fa, fb)
        distance = reg.residual if math.isfinite(reg.residual) else None
        corr = sample_correspondences(fa, fb, reg)
    return Similarity(
        a=body.a,
        b=body.b,
        mode=body.mode,
        distance=distance,
        correspondences=_corr_rows(state, ra, rb, corr.a_index, corr.b_index, corr.score),
    )


# --- embedding and classification ---------------------------------------------------


@root_router.get("/embedding", response_model=Embedding, responses=responses(422))
def get_embedding(
    request: Request,
    state: State,
    dim: Annotated[int, Query(ge=2, le=3)] = 2,
    method: EmbeddingMethod = EmbeddingMethod.MDS,
    scale_invariant: bool = False,
    n_neighbors: Annotated[int, Query(ge=1, le=100, description="Isomap's kNN.")] = 5,
) -> Embedding:
    """The library's clouds placed in 2-D or 3-D from their global descriptors."""
    snap = get_library(request).snapshot(state)
    key = ("embedding", method.value, dim, scale_invariant, n_neighbors)
    coords = snap.derived.get(key)
    if coords is None:
        X = snap.matrices[scale_invariant]
        coords = (
            embed(X, method=method.value, n_components=dim, n_neighbors=n_neighbors)
            if len(snap.ids)
            else np.zeros((0, dim))
        )
        snap.derived[key] = coords
    return Embedding(
        method=method,
        dim=dim,
        scale_invariant=scale_invariant,
        points=[
            EmbeddedCloud(
                cloud_id=cid,
                name=snap.names[i],
                labels=snap.labels.get(cid, []),
                coords=[float(x) for x in coords[i]],
            )
            for i, cid in enumerate(snap.ids)
        ],
    )


@router.get(
    "/{cloud_id}/classify", response_model=Classification, responses=responses(404, 409, 422)
)
def classify(
    cloud_id: str,
    request: Request,
    state: State,
    k: Annotated[int, Query(ge=1, le=100, description="Labelled neighbours that vote.")] = 5,
    scale_invariant: bool = False,
) -> Classification:
    """A label predicted from the nearest labelled clouds (each votes with its first label)."""
    snap = get_library(request).snapshot(state)
    i = _row(state, snap, cloud_id)
    d = _distances(snap, scale_invariant, i)
    others = [j for j in range(len(snap.ids)) if j != i]
    labels = [_first_label(snap.labels.get(snap.ids[j])) for j in others]
    pred = knn_predict(d[others], labels, k=k)
    return Classification(
        cloud_id=cloud_id,
        label=pred.label,
        confidence=pred.confidence,
        votes=pred.votes,
        neighbors=[
            Neighbor(
                cloud_id=snap.ids[others[n]],
                name=snap.names[others[n]],
                label=labels[n],
                distance=float(d[others[n]]),
            )
            for n in pred.neighbors.tolist()
        ],
    )


__all__ = [
    "LibraryCache",
    "parse_labels",
    "persistent_maxima",
    "root_router",
    "router",
]
