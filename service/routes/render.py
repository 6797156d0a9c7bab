"""``GET /v1/clouds/{id}/render.png``: the cloud coloured by HKS at one scale, maxima
marked, shaded by its normals, with a colour bar; or (``?compare=``) its deviation
from a reference part."""

from __future__ import annotations

import math
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.responses import Response

from api_schemas.results import MaximaKind
from jobs.artifacts import Artifact
from jobs.errors import ArtifactMissing
from jobs.store import ArtifactStore

from ..colorbar import ColorBar, format_value
from ..comparisons import default_tolerance
from ..errors import InvalidInput, responses
from ..render import MAX_SIDE, colormap, coolwarm, deviation_colors, encode_png, render, viridis
from ..state import State
from ..views import ready_cloud
from .inspection import compare as compare_clouds
from .maxima import PROVIDERS
from .results import resolve_scale

#: the deviation map is clipped at this many tolerances either side of 0
DEVIATION_CLIP = 3.0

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
    request: Request,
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
    shaded by the points' normals (one light), and a colour bar with the HKS range
    and the time t.

    ``compare=<reference>``: the scan posed on the reference (as
    ``/compare/{reference}`` registers it) coloured by its signed deviation
    (blue inside, red outside, symmetric around 0, clipped at 3 tolerances).
    The view is fixed (azimuth 35, elevation 25) unless given.
    """
    ready_cloud(state, cloud_id)
    pts = np.asarray(state.store.open_array(cloud_id, Artifact.POINTS))
    normals = _normals(state.store, cloud_id) if shade else None

    def picture(
        points: np.ndarray,
        colors: np.ndarray,
        normals: np.ndarray | None,
        bar: ColorBar,
        markers: np.ndarray | None = None,
    ) -> bytes:
        img = render(
            points,
            colors=colors,
            markers=markers,
            normals=normals,
            colorbar=bar if colorbar else None,
            azimuth=azimuth,
            elevation=elevation,
            width=width,
            height=height,
            point_size=point_size,
        )
        return encode_png(img)

    if compare is not None:
        if tolerance is not None and not math.isfinite(tolerance):
            raise InvalidInput("tolerance must be a finite positive number.")
        c = compare_clouds(request, state, cloud_id, compare)
        tol = float(tolerance) if tolerance is not None else default_tolerance(c.reference)
        limit = DEVIATION_CLIP * tol
        bar = ColorBar(
            colors=coolwarm,
            ticks=tuple(
                (0.5 + 0.5 * k / DEVIATION_CLIP, ("+" if k > 0 else "") + format_value(k * tol))
                for k in (-DEVIATION_CLIP, -1.0, 0.0, 1.0, DEVIATION_CLIP)
            ),
            title=("DEVIATION", f"TOL {format_value(tol)}"),
        )
        png = picture(
            c.posed,
            deviation_colors(c.deviation, limit),
            None if normals is None else normals @ c.rotation.T,
            bar,
        )
        return Response(
            png,
            media_type=PNG,
            headers={"X-HKS-Tolerance": repr(tol), "X-HKS-Reference": compare},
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
    return Response(
        picture(pts, colormap(values, lo, hi), normals, bar, markers),
        media_type=PNG,
        headers={"X-HKS-Scale": str(scale), "X-HKS-Time": repr(float(times[scale]))},
    )


def _normals(store: ArtifactStore, cloud_id: str) -> np.ndarray | None:
    """The stored normals; a cloud analysed before they were stored shades by depth."""
    try:
        return np.asarray(store.open_array(cloud_id, Artifact.NORMALS), dtype=np.float64)
    except ArtifactMissing:
        return None
