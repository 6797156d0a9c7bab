"""Highlights: the points whose HKS at one time is above a quantile (Figure 1 of the
paper), from the stored signature."""

from __future__ import annotations

import math
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, Response

from api_schemas.analysis import (
    Highlights,
)
from jobs.artifacts import Artifact

from ..errors import responses
from ..heavy import heavy
from ..state import State
from ..views import (
    cloud_offset,
    json_response,
    ready_cloud,
)
from .results import resolve_scale

router = APIRouter(prefix="/v1/clouds", tags=["analysis"])


#: most points a highlights answer lists (``?limit=``; ``count`` is the full number)
MAX_HIGHLIGHTS = 100_000


@router.get(
    "/{cloud_id}/highlights", response_model=Highlights, responses=responses(404, 409, 422, 503)
)
@heavy("highlights")
def get_highlights(
    cloud_id: str,
    state: State,
    t: Annotated[float | None, Query(gt=0, description="Time (default: large t).")] = None,
    scale: Annotated[int | None, Query(ge=0, description="Scale index instead of t.")] = None,
    quantile: Annotated[float, Query(gt=0, lt=1)] = 0.9,
    interpolate: Annotated[
        bool, Query(description="Interpolate between the two stored scales around t (log t).")
    ] = False,
    limit: Annotated[
        int,
        Query(ge=1, le=MAX_HIGHLIGHTS, description="Most points listed (the highest values)."),
    ] = 10_000,
) -> Response:
    """Points whose HKS at ``t`` is above its ``quantile`` over the cloud (Figure 1)."""
    rec = ready_cloud(state, cloud_id)
    times = np.asarray(state.store.open_array(cloud_id, Artifact.TIMES))
    sig = state.store.open_array(cloud_id, Artifact.SIGNATURE)
    # validates ?scale= / ?t=; the default is large t (hks.scales)
    col = resolve_scale(times, scale, t, default="large_t")
    logt = np.log(times)
    if t is not None and interpolate and len(times) > 1 and logt[0] < math.log(t) < logt[-1]:
        j = int(np.searchsorted(logt, math.log(t))) - 1
        w = (math.log(t) - logt[j]) / (logt[j + 1] - logt[j])
        values = (1.0 - w) * np.asarray(sig[:, j]) + w * np.asarray(sig[:, j + 1])
        used, t_used, interp = [j, j + 1], float(t), True
    else:
        used, values, t_used, interp = [col], np.asarray(sig[:, col]), float(times[col]), False
    thr = float(np.quantile(values, quantile))
    idx = np.flatnonzero(values > thr)
    count = int(idx.size)
    if count > limit:  # the best ``limit`` first, then the same order as for all
        idx = idx[np.argpartition(-values[idx], limit - 1)[:limit]]
    idx = idx[np.lexsort((idx, -values[idx]))]
    xyz = np.asarray(state.store.open_array(cloud_id, Artifact.POINTS)[idx]) + cloud_offset(rec)
    inputs = np.asarray(state.store.open_array(cloud_id, Artifact.INPUT_INDEX)[idx])
    body = Highlights(
        t=t_used,
        scales=used,
        interpolated=interp,
        quantile=quantile,
        threshold=thr,
        count=count,
        points=[],
    ).model_dump()
    vals = values[idx]
    body["points"] = [
        {"point_index": int(i), "input_index": int(inputs[k]), "xyz": xyz[k], "value": vals[k]}
        for k, i in enumerate(idx.tolist())
    ]
    return json_response(body)
