"""Segments: the persistence-based segmentation of the HKS at large t.

The default cut is precomputed by the worker; a custom ``threshold`` or
``n_segments`` computes (:func:`hks.segmentation.segment`, ~10 ms at 1e4 points)
over the stored smoothed column and neighbour graph."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, Response

from api_schemas.analysis import (
    SegmentInfo,
    Segments,
)
from hks.errors import HKSError
from hks.scales import large_t_scale
from hks.segmentation import segment
from jobs.artifacts import AnalysisSummary, Artifact

from ..errors import InvalidInput, responses
from ..heavy import LRU, heavy
from ..state import State
from ..views import (
    cloud_offset,
    finite_or_none,
    json_response,
    open_artifact,
    ready_cloud,
)

router = APIRouter(prefix="/v1/clouds", tags=["analysis"])


#: segmentations computed on request, per API process: (cloud, threshold, relative,
#: n_segments) -> (labels, rows, threshold); a cloud's results never change once it
#: succeeded, and a cloud id is never reused
_SEGMENTS: LRU[tuple[np.ndarray, list[tuple[int, int, int, float, float]], float]] = LRU(64)


@router.get(
    "/{cloud_id}/segments", response_model=Segments, responses=responses(404, 409, 422, 503)
)
@heavy("segmentation", when=lambda q: q["threshold"] is not None or q["n_segments"] is not None)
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
    analysis = AnalysisSummary.of(rec.summary)
    info = analysis.segmentation if analysis is not None else None
    times = np.asarray(store.open_array(cloud_id, Artifact.TIMES))
    col = info.scale if info is not None else large_t_scale(len(times))
    if threshold is not None and n_segments is not None:
        raise InvalidInput("Give ?threshold= or ?n_segments=, not both.")
    if threshold is None and n_segments is None:
        labels = np.asarray(open_artifact(store, cloud_id, Artifact.SEGMENT_LABELS, "segmentation"))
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
        tau = info.threshold if info is not None else float("nan")
        source = "precomputed"
    else:
        key = (cloud_id, threshold, relative, n_segments)
        cached = _SEGMENTS.get(key)
        if cached is None:
            fld = np.asarray(open_artifact(store, cloud_id, Artifact.SEGMENT_FIELD, "segmentation"))
            nb = np.asarray(store.open_array(cloud_id, Artifact.NEIGHBORS))
            mass = np.asarray(store.open_array(cloud_id, Artifact.MASS))
            try:
                seg = segment(
                    fld,
                    nb,
                    threshold=threshold,
                    relative=relative,
                    n_segments=n_segments,
                    mass=mass,
                )
            except HKSError as e:
                raise InvalidInput(str(e)) from None
            rows = [(s.label, s.seed_point, s.size, s.area, s.persistence) for s in seg.segments]
            cached = (seg.labels, rows, seg.threshold)
            _SEGMENTS.put(key, cached)
        labels, rows, tau = cached
        source = "computed"
    seeds = np.asarray([r[1] for r in rows], dtype=np.int64)
    xyz = np.asarray(store.open_array(cloud_id, Artifact.POINTS)[seeds]) + cloud_offset(rec)
    inputs = np.asarray(store.open_array(cloud_id, Artifact.INPUT_INDEX)[seeds])
    segments = [
        SegmentInfo(
            label=lab,
            size=size,
            seed_point=seed,
            seed_input_index=int(inputs[k]),
            seed_xyz=tuple(xyz[k].tolist()),
            area=area,
            persistence=finite_or_none(p),
        ).model_dump()
        for k, (lab, seed, size, area, p) in enumerate(rows)
    ]
    return json_response(
        {
            "t": float(times[col]),
            "scale": col,
            "threshold": tau,
            "source": source,
            "labels": np.ascontiguousarray(labels, dtype=np.int64),
            "segments": segments,
        }
    )
