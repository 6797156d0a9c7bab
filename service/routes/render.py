"""``GET /v1/clouds/{id}/render.png``: the cloud coloured by HKS at one scale, maxima
marked, shaded by its normals, with a colour bar; or (``?compare=``) its deviation
from a reference part."""

from __future__ import annotations

import asyncio
import math
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response

from api_schemas.results import MaximaKind
from jobs.artifacts import Artifact
from jobs.errors import ArtifactMissing
from jobs.store import ArtifactStore

from ..colorbar import ColorBar, format_value
from ..comparisons import default_tolerance
from ..errors import Busy, InvalidInput, responses
from ..render import (
    MAX_SIDE,
    colormap,
    coolwarm,
    deviation_colors,
    effective_point_size,
    encode_png,
    plot_width,
    render,
    splat_subset,
    viridis,
)
from ..state import AppState, State
from ..views import ready_cloud
from .inspection import compare as compare_clouds
from .maxima import PROVIDERS
from .results import resolve_scale

router = APIRouter(prefix="/v1/clouds", tags=["pictures"])

PNG = "image/png"
#: how long a render waits for one of the RENDER_CONCURRENCY slots before 503
RENDER_WAIT_S = 30.0
#: the deviation map is clipped at this many tolerances either side of 0
DEVIATION_CLIP = 3.0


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
    shade: Annotated[bool, Query(description="Shade by the estimated normals.")] = True,
    colorbar: Annotated[bool, Query(description="Draw the colour bar.")] = True,
    compare: Annotated[
        str | None,
        Query(description="A reference cloud id: draw the deviation map against it instead."),
    ] = None,
    tolerance: Annotated[
        float | None,
        Query(gt=0, description="With compare: the tolerance (default as in compare)."),
    ] = None,
) -> Response:
    """A PNG of the cleaned points (orthographic, z up) coloured by HKS (viridis,
    1st..99th percentile of that scale), with the largest one-ring maxima ringed,
    shaded by the points' normals (Lambert: a key and a fill light), and a colour
    bar with the HKS range and the time t.

    ``compare=<reference>``: the scan posed on the reference (as
    ``/compare/{reference}`` registers it) coloured by its signed deviation
    (blue inside, red outside, symmetric around 0, clipped at 3 tolerances).
    The view is fixed (azimuth 35, elevation 25) unless given.  The work of one
    picture is bounded: over ``RENDER_MAX_SPLATS`` (points x point_size^2) every k-th
    point is drawn (``X-HKS-Points-Drawn`` says how many); at most
    ``RENDER_CONCURRENCY`` are drawn at once (the others wait, without holding a
    thread, up to ``RENDER_WAIT_S``, then 503 with ``Retry-After``).
    """
    if tolerance is not None and not math.isfinite(tolerance):
        raise InvalidInput("tolerance must be a finite positive number.")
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
            request,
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
            shade=shade,
            colorbar=colorbar,
            compare=compare,
            tolerance=tolerance,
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
    request: Request,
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
    shade: bool,
    colorbar: bool,
    compare: str | None,
    tolerance: float | None,
) -> Response:
    ready_cloud(state, cloud_id)
    pts = np.asarray(state.store.open_array(cloud_id, Artifact.POINTS))
    normals = _normals(state.store, cloud_id) if shade else None

    def picture(
        points: np.ndarray,
        colors: np.ndarray,
        normals: np.ndarray | None,
        bar: ColorBar,
        markers: np.ndarray | None = None,
    ) -> tuple[bytes, int]:
        """The PNG and the number of points drawn."""
        used = bar if colorbar else None
        img = render(
            points,
            colors=colors,
            markers=markers,
            normals=normals,
            colorbar=used,
            azimuth=azimuth,
            elevation=elevation,
            width=width,
            height=height,
            point_size=point_size,
            max_splats=state.settings.RENDER_MAX_SPLATS,
        )
        n = points.shape[0]
        size = effective_point_size(n, plot_width(width, height, used), height, point_size)
        return encode_png(img), len(splat_subset(n, size, state.settings.RENDER_MAX_SPLATS))

    if compare is not None:
        c = compare_clouds(request, state, cloud_id, compare)
        tol = float(tolerance) if tolerance is not None else default_tolerance(c.reference)
        bar = ColorBar(
            colors=coolwarm,
            ticks=tuple(
                (0.5 + 0.5 * k / DEVIATION_CLIP, ("+" if k > 0 else "") + format_value(k * tol))
                for k in (-DEVIATION_CLIP, -1.0, 0.0, 1.0, DEVIATION_CLIP)
            ),
            title=("DEVIATION", f"TOL {format_value(tol)}"),
        )
        png, drawn = picture(
            c.posed,
            deviation_colors(c.deviation, DEVIATION_CLIP * tol),
            None if normals is None else normals @ c.rotation.T,
            bar,
        )
        return Response(
            png,
            media_type=PNG,
            headers={
                "X-HKS-Tolerance": repr(tol),
                "X-HKS-Reference": compare,
                "X-HKS-Points-Drawn": str(drawn),
            },
        )
    times = state.store.open_array(cloud_id, Artifact.TIMES)
    scale = resolve_scale(times, scale, t, default="middle")
    values = np.asarray(state.store.open_array(cloud_id, Artifact.SIGNATURE)[:, scale])
    finite = values[np.isfinite(values)]
    lo, hi = (float(x) for x in np.percentile(finite, [1, 99])) if finite.size else (0.0, 1.0)
    markers = None
    if maxima and max_markers:
        markers, _ = PROVIDERS[MaximaKind.ONE_RING](state.store, cloud_id, scale, max_markers)
    bar = ColorBar(
        colors=viridis,
        ticks=(
            (0.0, format_value(lo)),
            (0.5, format_value((lo + hi) / 2)),
            (1.0, format_value(hi)),
        ),
        title=("HKS", f"t = {format_value(float(times[scale]))}"),
    )
    png, drawn = picture(pts, colormap(values, lo, hi), normals, bar, markers)
    return Response(
        png,
        media_type=PNG,
        headers={
            "X-HKS-Scale": str(scale),
            "X-HKS-Time": repr(float(times[scale])),
            "X-HKS-Points-Drawn": str(drawn),
        },
    )


def _normals(store: ArtifactStore, cloud_id: str) -> np.ndarray | None:
    """The stored normals; a cloud analysed before they were stored shades by depth."""
    try:
        return np.asarray(store.open_array(cloud_id, Artifact.NORMALS), dtype=np.float64)
    except ArtifactMissing:
        return None
