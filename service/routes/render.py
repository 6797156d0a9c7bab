"""``GET /v1/clouds/{id}/render.png``: the cloud coloured by HKS at one scale, maxima marked."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query
from fastapi.responses import Response

from api_schemas.results import MaximaKind
from jobs.artifacts import Artifact

from ..errors import responses
from ..render import MAX_SIDE, encode_png, render
from ..state import State
from ..views import ready_cloud
from .maxima import PROVIDERS
from .results import resolve_scale

router = APIRouter(prefix="/v1/clouds", tags=["pictures"])

PNG = "image/png"


@router.get(
    "/{cloud_id}/render.png",
    response_class=Response,
    responses={**responses(404, 409, 422), 200: {"content": {PNG: {}}}},
)
def get_render(
    cloud_id: str,
    state: State,
    t: Annotated[float | None, Query(gt=0, description="Time; the nearest stored scale.")] = None,
    scale: Annotated[int | None, Query(ge=0, description="Scale index (default: middle).")] = None,
    maxima: Annotated[bool, Query(description="Mark the one-ring maxima.")] = True,
    max_markers: Annotated[int, Query(ge=0, le=500, description="Largest maxima marked.")] = 20,
    azimuth: Annotated[float, Query(ge=-360, le=360, description="Degrees about +z.")] = 35.0,
    elevation: Annotated[float, Query(ge=-90, le=90, description="Degrees above xy.")] = 25.0,
    width: Annotated[int, Query(ge=16, le=MAX_SIDE)] = 640,
    height: Annotated[int, Query(ge=16, le=MAX_SIDE)] = 480,
    point_size: Annotated[int | None, Query(ge=1, le=16, description="Splat size, px.")] = None,
) -> Response:
    """A PNG of the cleaned points (orthographic, z up) coloured by HKS (viridis,
    1st..99th percentile of that scale), with the largest one-ring maxima ringed.

    The view is fixed (azimuth 35, elevation 25) unless given.
    """
    ready_cloud(state, cloud_id)
    times = state.store.open_array(cloud_id, Artifact.TIMES)
    scale = resolve_scale(times, scale, t, default="middle")
    pts = state.store.open_array(cloud_id, Artifact.POINTS)
    values = np.asarray(state.store.open_array(cloud_id, Artifact.SIGNATURE)[:, scale])
    markers = None
    if maxima and max_markers:
        markers, _ = PROVIDERS[MaximaKind.ONE_RING](state.store, cloud_id, scale, max_markers)
    img = render(
        np.asarray(pts),
        values,
        markers=markers,
        azimuth=azimuth,
        elevation=elevation,
        width=width,
        height=height,
        point_size=point_size,
    )
    return Response(
        encode_png(img),
        media_type=PNG,
        headers={"X-HKS-Scale": str(scale), "X-HKS-Time": repr(float(times[scale]))},
    )
