"""Similar clouds (``GET .../similar``) and the similarity of two (``POST /v1/similarity``).

Global mode reads the cached library's descriptor matrix.  Partial mode computes:
it registers the scan rigidly onto a shortlist of models
(:func:`hks.partial.rank_partial`, :func:`hks.registration.register`, ~50-100 ms a
pair), since no stored quantity says whether one cloud is a piece of another."""

from __future__ import annotations

import math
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
from hks.partial import rank_partial, sample_correspondences
from hks.registration import register
from jobs.artifacts import Artifact
from jobs.records import CloudRecord
from jobs.store import ArtifactStore

from ..errors import responses
from ..heavy import heavy
from ..library_cache import FeaturesUnavailable, LibraryCache
from ..state import AppState, State
from ..views import cloud_offset, library_row, library_view, no_artifact, ready_cloud

router = APIRouter(prefix="/v1/clouds", tags=["analysis"])
root_router = APIRouter(prefix="/v1", tags=["analysis"])


def _features(lib: LibraryCache, store: ArtifactStore, cloud_id: str) -> FeatureSet:
    """The cloud's feature set, or 409 saying why it has none."""
    try:
        return lib.features(store, cloud_id)
    except FeaturesUnavailable:
        raise no_artifact(cloud_id, "feature set") from None


# models registered for a partial query (the rest are ranked by descriptor distance)
PARTIAL_SHORTLIST = 16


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
    library).  ``partial``: the directed partial-matching distance from this
    cloud's features: the library is shortlisted by the pose-free feature-descriptor
    distance, and the ``PARTIAL_SHORTLIST`` nearest are registered rigidly (~50-100 ms
    each); the distance is the registration residual.
    """
    lib = state.library
    snap = library_view(state)
    if mode == MatchMode.GLOBAL:
        i = library_row(state, snap, cloud_id)
        order, dist = snap.nearest(scale_invariant, i, limit)
        ranked = list(zip(order.tolist(), dist.tolist(), strict=True))
    else:
        if cloud_id not in snap.index:
            ready_cloud(state, cloud_id)
        q = _features(lib, state.store, cloud_id)
        cand: list[int] = []
        feats: list[FeatureSet] = []
        for j, cid in enumerate(snap.ids):
            if cid == cloud_id:
                continue
            try:
                feats.append(lib.features(state.store, cid))
            except FeaturesUnavailable:  # too large, or another version's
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
