"""``GET /v1/clouds/{id}/render.png``: the cloud coloured by HKS at one scale, maxima marked."""

from __future__ import annotations

import asyncio
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response

from api_schemas.results import MaximaKind
from jobs.artifacts import Artifact

from ..errors import Busy, responses
from ..render import MAX_SIDE, effective_point_size, encode_png, render, splat_subset
from ..state import AppState, State
from ..views import ready_cloud
from .maxima import PROVIDERS
from .results import resolve_scale

router = APIRouter(prefix="/v1/clouds", tags=["pictures"])

PNG = "image/png"
#: how long a render waits for one of the RENDER_CONCURRENCY slots before 503
RENDER_WAIT_S = 30.0


@router.get(
    "/{cloud_id}/render.png",
    response_class=Response,
    responses={**responses(404, 409, 422, 503), 200: {"content": {PNG: {}}}},
)
async def get_render(
    cloud_id: str,
    request: Request,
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

    The view is fixed (azimuth 35, elevation 25) unless given.  The work of one
    picture is bounded: over ``RENDER_MAX_SPLATS`` (points x point_size^2) every k-th
    point is drawn (``X-HKS-Points-Drawn`` says how many); at most
    ``RENDER_CONCURRENCY`` are drawn at once (the others wait, without holding a
    thread, up to ``RENDER_WAIT_S``, then 503 with ``Retry-After``).
    """
    slots = _render_slots(request, state.settings.RENDER_CONCURRENCY)
    try:
        await asyncio.wait_for(slots.acquire(), RENDER_WAIT_S)
    except TimeoutError:
        raise Busy(
            f"{state.settings.RENDER_CONCURRENCY} pictures are being drawn and none finished "
            f"in {RENDER_WAIT_S:.0f} s; retry shortly.",
            retry_after_s=5,
        ) from None
    try:
        return await run_in_threadpool(
            _draw,
            state,
            cloud_id,
            t=t,
            scale=scale,
            maxima=maxima,
            max_markers=max_markers,
            azimuth=azimuth,
            elevation=elevation,
            width=width,
            height=height,
            point_size=point_size,
        )
    finally:
        slots.release()


def _render_slots(request: Request, n: int) -> asyncio.Semaphore:
    """The app's render semaphore, made in the event loop that serves it."""
    loop = asyncio.get_running_loop()
    cur = getattr(request.app.state, "render_slots", None)
    if cur is None or cur[0] is not loop:
        cur = (loop, asyncio.Semaphore(n))
        request.app.state.render_slots = cur
    sem: asyncio.Semaphore = cur[1]
    return sem


def _draw(
    state: AppState,
    cloud_id: str,
    *,
    t: float | None,
    scale: int | None,
    maxima: bool,
    max_markers: int,
    azimuth: float,
    elevation: float,
    width: int,
    height: int,
    point_size: int | None,
) -> Response:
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
        max_splats=state.settings.RENDER_MAX_SPLATS,
    )
    size = effective_point_size(pts.shape[0], width, height, point_size)
    drawn = len(splat_subset(pts.shape[0], size, state.settings.RENDER_MAX_SPLATS))
    return Response(
        encode_png(img),
        media_type=PNG,
        headers={
            "X-HKS-Scale": str(scale),
            "X-HKS-Time": repr(float(times[scale])),
            "X-HKS-Points-Drawn": str(drawn),
        },
    )
