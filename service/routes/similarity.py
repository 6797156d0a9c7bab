"""Similar clouds (``GET .../similar``) and the similarity of two (``POST /v1/similarity``).

Global mode reads the cached library's descriptor matrix.  Partial mode votes
with the scan's local shape descriptors in the cached library's index
(:meth:`service.library_cache.LibraryCache.part_index`), poses the best-voted
clouds coarsely and registers the best few rigidly, searching next to each
registered pose (:func:`hks.partial.identify`, :func:`hks.registration.search_around`),
then refines the top hit's pose on the full-resolution clouds
(:func:`hks.inspection.refine_pose`)."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query

from api_schemas.analysis import (
    Correspondence,
    MatchMode,
    Similar,
    Similarity,
    SimilarityRequest,
    SimilarResult,
)
from hks.correspondences import match_features
from hks.descriptors import descriptor_distance
from hks.feature_sets import FeatureSet
from hks.inspection import refine_pose
from hks.partial import identify, sample_correspondences
from hks.registration import Registration, register
from jobs.artifacts import Artifact
from jobs.errors import ArtifactMissing
from jobs.records import CloudRecord
from jobs.store import ArtifactStore

from ..errors import responses
from ..heavy import heavy
from ..library_cache import FeaturesUnavailable, LibraryCache
from ..state import AppState, State
from ..views import (
    cloud_offset,
    library_row,
    library_view,
    no_artifact,
    ready_cloud,
    unavailable_reason,
)

router = APIRouter(prefix="/v1/clouds", tags=["analysis"])
root_router = APIRouter(prefix="/v1", tags=["analysis"])


def _features(lib: LibraryCache, store: ArtifactStore, cloud_id: str) -> FeatureSet:
    """The cloud's feature set, or 409 saying why it has none."""
    try:
        return lib.features(store, cloud_id)
    except FeaturesUnavailable:
        reason = unavailable_reason(store, cloud_id, Artifact.FEATURES)
        raise no_artifact(cloud_id, "feature set", reason) from None


#: partial hits whose pose is refined on the full-resolution clouds (the rest keep
#: the pose of the registration of the feature sets' samples)
REFINED_HITS = 1


@router.get("/{cloud_id}/similar", response_model=Similar, responses=responses(404, 409, 422, 503))
@heavy("partial similarity", when=lambda q: q["mode"] == MatchMode.PARTIAL)
def get_similar(
    cloud_id: str,
    state: State,
    limit: Annotated[int, Query(ge=1, le=1000)] = 10,
    mode: MatchMode = MatchMode.GLOBAL,
    scale_invariant: Annotated[
        bool, Query(description="Ignore size (global mode): parts scanned in other units.")
    ] = False,
) -> Similar:
    """The library ranked by distance to this cloud, nearest first (itself excluded).

    ``global``: the stored global descriptors (one matrix product over the cached
    library).  ``partial``: which clouds this one is a piece of
    (:func:`hks.partial.identify`): its local shape descriptors vote in the cached
    index of the caller's library, the best-voted clouds are posed coarsely and the
    ``hks.partial.VERIFIED`` best by :func:`hks.partial.coarse_check` registered
    rigidly; the distance
    (:func:`hks.partial.match_distance`) is two-sided: how well all of the scan lies
    on the model under that pose (``support_residual``) and how much of the model
    surface visible from the scan's view direction it explains (``unseen``: the
    fraction it does not), and the top hit's pose is refined on the full-resolution
    clouds.  Clouds the vote left out are not listed.
    """
    lib = state.library
    snap = library_view(state)
    poses: dict[int, tuple[np.ndarray, Registration]] = {}
    unseen: dict[int, float] = {}
    if mode == MatchMode.GLOBAL:
        i = library_row(state, snap, cloud_id)
        order, dist = snap.nearest(scale_invariant, i, limit)
        ranked = list(zip(order.tolist(), dist.tolist(), strict=True))
    else:
        if cloud_id not in snap.index:
            ready_cloud(state, cloud_id)
        q = _features(lib, state.store, cloud_id)
        index = lib.part_index(state.store, snap, exclude=cloud_id)
        hits = identify(
            q,
            index,
            lambda cid: lib.features(state.store, cid),
            exclude=(cloud_id,),
            query=lib.query_entry(state.store, cloud_id, q),
        )[:limit]
        # the views this query made of the models it checked, of entries stored
        # without them (an old library, upgraded a few entries a query)
        lib.store_views(state.store)
        ranked = [(snap.index[h.key], h.distance) for h in hits]
        scan = ready_cloud(state, cloud_id)
        for rank, h in enumerate(hits):
            reg = h.registration
            if reg is None or not math.isfinite(reg.residual):
                continue
            model = ready_cloud(state, h.key)
            if rank < REFINED_HITS:
                # identify searched next to each registration's pose already (a
                # trimmed-ICP minimum with part of the scan off the model); the
                # top hit's is refined at full resolution
                reg = _refined(state, scan, model, reg)
            poses[snap.index[h.key]] = (
                _pose_in_input_frames(reg, cloud_offset(scan), cloud_offset(model)),
                reg,
            )
            if h.visibility is not None:
                unseen[snap.index[h.key]] = h.visibility.unseen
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
                pose=poses[j][0].tolist() if j in poses else None,
                residual=float(poses[j][1].residual) if j in poses else None,
                overlap=float(poses[j][1].overlap) if j in poses else None,
                support_residual=_finite_or_none(poses[j][1].support_residual)
                if j in poses
                else None,
                unseen=unseen.get(j),
            )
            for j, d in ranked
        ],
    )


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _refined(
    state: AppState, scan: CloudRecord, model: CloudRecord, reg: Registration
) -> Registration:
    """The registration with its pose refined by trimmed point-to-plane ICP of the
    scan's analysed points onto the model's (their stored normals): the samples
    the registration used are 1,024 points, a few spacings apart, and leave the
    rotation a degree or more off on a small view."""
    from ..comparisons import GATE_SPACINGS, _spacing, reference_normals

    try:
        scan_pts = np.asarray(state.store.open_array(scan.cloud_id, Artifact.POINTS))
        model_pts = np.asarray(state.store.open_array(model.cloud_id, Artifact.POINTS))
        normals = reference_normals(state.store, model)
    except ArtifactMissing:
        return reg
    gate = GATE_SPACINGS * max(_spacing(scan), _spacing(model))  # as compare's
    R, t, _ = refine_pose(scan_pts, model_pts, normals, reg.rotation, reg.translation, gate=gate)
    return replace(reg, rotation=R, translation=t)


def _pose_in_input_frames(
    reg: Registration, scan_offset: np.ndarray, model_offset: np.ndarray
) -> np.ndarray:
    """The registration's pose (analysed, centred frames) as a 4x4 between the
    uploaded coordinates: ``x_model = R (x_scan - o_s) + t + o_m``."""
    T = np.eye(4)
    T[:3, :3] = reg.rotation
    T[:3, 3] = reg.translation + model_offset - reg.rotation @ scan_offset
    return T


# --- similarity of two clouds -------------------------------------------------------


def _corr_rows(
    state: AppState,
    a: CloudRecord,
    b: CloudRecord,
    ai: np.ndarray,
    bi: np.ndarray,
    score: np.ndarray,
) -> list[Correspondence]:
    pa = np.asarray(state.store.open_array(a.cloud_id, Artifact.POINTS)[ai]) + cloud_offset(a)
    pb = np.asarray(state.store.open_array(b.cloud_id, Artifact.POINTS)[bi]) + cloud_offset(b)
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


@root_router.post("/similarity", response_model=Similarity, responses=responses(404, 409, 422, 503))
@heavy("similarity")
def post_similarity(body: SimilarityRequest, state: State) -> Similarity:
    """Distance of two clouds and correspondences between their feature points.

    ``global``: the descriptor distance, correspondences on all scales.
    ``partial``: ``a`` is a partial scan of ``b``: the residual of the rigid pose
    under which ``a`` lies on ``b`` (found through HKS feature matches), and the
    dense point pairs of that pose.
    """
    lib = state.library
    ra, rb = ready_cloud(state, body.a), ready_cloud(state, body.b)
    fa, fb = _features(lib, state.store, body.a), _features(lib, state.store, body.b)
    if body.mode == MatchMode.GLOBAL:
        snap = library_view(state)
        da = snap.descriptors[library_row(state, snap, body.a)]
        db = snap.descriptors[library_row(state, snap, body.b)]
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
