"""``GET /v1/clouds/{id}/view``: a small self-contained HTML viewer of one cloud.

Plain JavaScript and a 2D canvas (no build step, no CDN): it fetches the points,
their normals and one signature column at a time as ``.npy``, colours by HKS
with a scale slider, shades by the normals (Lambert), draws a colour bar with
the HKS range and t, rings the one-ring maxima, and colours by segment when the
server has ``/segments`` (the toggle is disabled otherwise).  ``?match=<ref>``
shows the scan posed on the reference part by ``/compare/<ref>`` (the part in
grey; a toggle colours the scan by its deviation).  Query parameters set the
initial state (``scale``, ``rotate=0``, ``azimuth``, ``elevation``,
``maxima=0``, ``segments=1``, ``match``, ``deviation=1``, ``tolerance``), which
is also how the browser test drives it.
"""

from __future__ import annotations

import json
from functools import cache
from importlib import resources

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from ..auth import UNAUTHENTICATED_VIEW
from ..errors import responses
from ..state import State
from ..views import get_cloud

router = APIRouter(prefix="/v1/clouds", tags=["pictures"])


@cache
def _template() -> str:
    return resources.files("service").joinpath("static/viewer.html").read_text("utf-8")


@router.get("/{cloud_id}/view", response_class=HTMLResponse, responses=responses(404))
def get_viewer(cloud_id: str, state: State, request: Request) -> HTMLResponse:
    """The viewer page (the page itself says when the analysis has not succeeded yet).

    Without an API key (a browser opening the page cannot send one) the page is
    served without looking the cloud up; its data requests carry ``#key=``."""
    if not request.scope.get("state", {}).get(UNAUTHENTICATED_VIEW):
        cloud_id = get_cloud(state, cloud_id)[0].cloud_id
    # ids are [a-z0-9_]; json.dumps keeps even a surprise from breaking out of the string
    page = _template().replace("__CLOUD_ID__", json.dumps(cloud_id).replace("<", "\\u003c"))
    return HTMLResponse(page, headers={"Cache-Control": "no-cache"})
