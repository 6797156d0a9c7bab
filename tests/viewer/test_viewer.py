"""The HTML viewer in a real headless Chromium: the page loads, draws a
non-empty shaded canvas with its colour bar, moving the scale slider (set by
?scale=) changes it, and the match view (?match=) shows the scan on the part."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from service_testkit import FAST_PARAMS, analyse, analyse_all

from synthetic import scans, shapes
from synthetic.meshes import bracket, sample_mesh


@pytest.fixture(scope="module")
def cloud(client, env) -> str:  # type: ignore[no-untyped-def]
    f = analyse(client, shapes.cube(3000, seed=11), env=env, params=FAST_PARAMS, name="viewer")
    assert f.job["status"] == "succeeded", f.job
    return f.cloud_id


def _attr(dom: str, element: str, name: str) -> str | None:
    m = re.search(rf"<{element}\b[^>]*\b{name}=\"([^\"]*)\"", dom)
    return m.group(1) if m else None


def _pixels(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.int16)


def test_page_is_served(client, cloud: str) -> None:  # type: ignore[no-untyped-def]
    r = client.get(f"/v1/clouds/{cloud}/view")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert f'"{cloud}"' in r.text and "<canvas" in r.text and "__CLOUD_ID__" not in r.text
    missing = client.get("/v1/clouds/cld_00000000000000000000000000/view")
    assert missing.status_code == 404
    assert missing.headers["content-type"].startswith("application/problem+json")


def test_page_draws_and_the_slider_changes_the_picture(
    browser, live_url: str, cloud: str, tmp_path: Path, client
) -> None:  # type: ignore[no-untyped-def]
    n_times = len(client.get(f"/v1/clouds/{cloud}").json()["times"])
    base = f"{live_url}/v1/clouds/{cloud}/view?rotate=0&azimuth=35&elevation=25"

    dom = browser.dom(base + "&scale=0")
    assert _attr(dom, "body", "data-state") == "ready", dom[-3000:]
    assert _attr(dom, "body", "data-scale") == "0"
    assert int(_attr(dom, "canvas", "data-painted") or 0) > 20_000  # pixels the cloud covers
    assert int(_attr(dom, "body", "data-maxima") or 0) >= 1
    # segments: coloured when the server has them, the toggle disabled when not
    assert _attr(dom, "body", "data-segments") in ("available", "unavailable")
    assert _attr(dom, "body", "data-shading") == "normals"  # the stored normals light it
    assert _attr(dom, "body", "data-colorbar") == "HKS"

    low = _pixels(browser.screenshot(base + "&scale=0", tmp_path / "low.png"))
    high = _pixels(browser.screenshot(base + f"&scale={n_times - 1}", tmp_path / "high.png"))
    assert low.shape == high.shape
    canvas_rows = slice(60, low.shape[0])  # below the toolbar
    drawn = (low[canvas_rows] < 245).any(axis=2).mean()
    assert drawn > 0.05, f"the canvas is nearly empty ({drawn:.1%} drawn)"
    changed = (np.abs(low - high)[canvas_rows].sum(axis=2) > 30).mean()
    assert changed > 0.02, f"moving the slider changed only {changed:.2%} of the picture"
    # the colour bar at the right: viridis from purple (bottom) to yellow (top)
    bar = low[canvas_rows, -130:]
    yellow = (bar[..., 0] > 200) & (bar[..., 1] > 200) & (bar[..., 2] < 90)
    purple = (bar[..., 0] < 90) & (bar[..., 1] < 40) & (bar[..., 2] > 70)
    assert yellow.sum() > 50 and purple.sum() > 50, "no colour bar"
    assert np.argwhere(yellow)[:, 0].mean() < np.argwhere(purple)[:, 0].mean()
    assert _attr(dom, "canvas", "data-painted-reference") == "0"  # no match: one cloud

    if _attr(dom, "body", "data-segments") == "available":  # the segments toggle recolours
        seg = _pixels(browser.screenshot(base + "&scale=0&segments=1", tmp_path / "seg.png"))
        assert (np.abs(seg - low)[canvas_rows].sum(axis=2) > 30).mean() > 0.02


def test_unknown_or_unready_cloud_says_so(browser, live_url: str, client) -> None:  # type: ignore[no-untyped-def]
    from service_testkit import ply_bytes, upload

    r = upload(client, ply_bytes(shapes.sphere(10, seed=1)))  # fails: too few points
    cid = r.json()["cloud_id"]
    from service_testkit import wait_job

    wait_job(client, r.json()["job_id"])
    dom = browser.dom(f"{live_url}/v1/clouds/{cid}/view?rotate=0")
    assert _attr(dom, "body", "data-state") == "error"
    assert "failed" in dom


@pytest.fixture(scope="module")
def match(client, env) -> tuple[str, str]:  # type: ignore[no-untyped-def]
    """The bracket as the reference, and a single-view scan of it in another pose."""
    V, F = bracket()
    ref, _ = sample_mesh(V, F, 3000, seed=1)
    pts, nrm = sample_mesh(V, F, 3000, seed=2)
    seen = nrm @ np.array([0.41, -0.82, 0.41]) > 0.2  # front-facing from one direction
    scan = pts[seen] @ scans.random_rotation(6).T + [30.0, -4.0, 9.0]
    params = {"n_eigenpairs": 40, "n_scales": 24}
    ids = []
    for f in analyse_all(
        client, [(ref, "bracket"), (scan, "bracket view")], env=env, params=params
    ):
        assert f.job["status"] == "succeeded", f.job
        ids.append(f.cloud_id)
    return ids[0], ids[1]


def test_match_view_shows_the_scan_on_the_part(
    browser, live_url: str, match: tuple[str, str], tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    ref, scan = match
    url = f"{live_url}/v1/clouds/{scan}/view?match={ref}&rotate=0&azimuth=-50&elevation=30"
    dom = browser.dom(url)
    assert _attr(dom, "body", "data-state") == "ready", dom[-3000:]
    assert _attr(dom, "body", "data-match") == "ready"
    # both clouds are on the canvas: the scan where it was seen, the part around it
    assert int(_attr(dom, "canvas", "data-painted-scan") or 0) > 5_000
    assert int(_attr(dom, "canvas", "data-painted-reference") or 0) > 5_000
    assert "on bracket (grey)" in dom
    img = _pixels(browser.screenshot(url, tmp_path / "match.png"))[60:, :-130]
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    grey = (np.abs(r - g) < 6) & (np.abs(g - b) < 6) & (r > 60) & (r < 235)
    coloured = (np.max(img, axis=2) - np.min(img, axis=2)) > 40
    assert grey.mean() > 0.02 and coloured.mean() > 0.02, (grey.mean(), coloured.mean())
    # coloured by deviation: the colour bar says so
    dev = browser.dom(url + "&deviation=1")
    assert _attr(dev, "body", "data-colorbar") == "deviation", dev[-3000:]
    # an unknown reference: the page says what is wrong
    bad = browser.dom(f"{live_url}/v1/clouds/{scan}/view?match=cld_00000000000000000000000000")
    assert _attr(bad, "body", "data-state") == "error"
