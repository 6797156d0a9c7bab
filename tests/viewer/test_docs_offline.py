"""``/docs`` (Swagger UI) and ``/redoc`` render with no network but the server's.

Chromium resolves no host name except the loopback address (every other name is
NOTFOUND), as on an air-gapped factory network: pages that load their scripts
from a CDN stay blank there (FastAPI's defaults did).
"""

from __future__ import annotations

import re

import httpx

#: every host name unresolvable except 127.0.0.1: no CDN, no fonts, no telemetry
OFFLINE = ("--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",)


def test_docs_pages_name_only_local_assets(live_url: str) -> None:
    for page in ("/docs", "/redoc"):
        html = httpx.get(live_url + page).text
        urls = re.findall(r"""(?:src|href)=["']([^"']+)""", html) + re.findall(
            r"""url: ?["']([^"']+)""", html
        )
        assert urls, html
        assert all(u.startswith("/") for u in urls), urls  # nothing from another host
        for u in urls:
            r = httpx.get(live_url + u)
            assert r.status_code == 200 and r.content, u


def test_swagger_ui_shows_the_endpoints_offline(browser, live_url: str) -> None:  # type: ignore[no-untyped-def]
    dom = browser.dom(f"{live_url}/docs", *OFFLINE)
    # operations are drawn by Swagger UI's script from /openapi.json
    assert dom.count('class="opblock ') >= 10 or dom.count("opblock-summary-path") >= 10, dom[:2000]
    for path in ("/v1/clouds", "/v1/clouds/{cloud_id}/maxima", "/v1/jobs/{job_id}"):
        assert f'data-path="{path}"' in dom, path
    assert "Upload a point cloud and queue its analysis" in dom


def test_redoc_renders_offline(browser, live_url: str) -> None:  # type: ignore[no-untyped-def]
    dom = browser.dom(f"{live_url}/redoc", *OFFLINE)
    assert "Upload a point cloud and queue its analysis" in dom, dom[:2000]
    assert "/v1/clouds/{cloud_id}/maxima" in dom
