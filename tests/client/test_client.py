"""The Python client against the real app (real redis-server, real workers)."""

from __future__ import annotations

import io

import httpx
import numpy as np
import pytest
from service_testkit import FAST_PARAMS, ply_bytes

from api_schemas.jobs import JobStatus
from hks_client import HKSClient
from hks_client import errors as E
from synthetic import shapes


@pytest.fixture(scope="module")
def hc(client) -> HKSClient:  # type: ignore[no-untyped-def]
    return HKSClient(http=client)


@pytest.fixture(scope="module")
def cube(hc: HKSClient) -> str:
    created = hc.upload(
        ply_bytes(shapes.cube(3000, seed=3)), filename="cube.ply", params=FAST_PARAMS, name="cube"
    )
    assert created.status == JobStatus.QUEUED
    seen = []
    job = hc.wait(created.job_id, timeout=120, poll=0.05, on_progress=seen.append)
    assert job.status == JobStatus.SUCCEEDED and job.progress == 1.0
    assert seen[-1] == job and len(seen) >= 1
    return created.cloud_id


def test_signature_as_numpy_matches_json(hc: HKSClient, client, cube: str) -> None:  # type: ignore[no-untyped-def]
    meta = hc.cloud(cube)
    assert meta.name == "cube" and meta.times is not None and meta.n_points
    sig = hc.signature(cube)
    assert sig.dtype == np.float64 and sig.shape == (meta.n_points, len(meta.times))
    part = hc.signature(cube, scales=[0, 5])
    np.testing.assert_array_equal(part, sig[:, [0, 5]])
    by_time = hc.signature(cube, times=[meta.times[3]])
    np.testing.assert_array_equal(by_time[:, 0], sig[:, 3])
    j = client.get(f"/v1/clouds/{cube}/signature", params={"scales": "5"}).json()
    np.testing.assert_allclose(np.asarray(j["values"])[:, 0], sig[:, 5])


def test_points_and_maxima(hc: HKSClient, cube: str) -> None:
    xyz, idx = hc.points(cube)
    assert xyz.shape == (idx.shape[0], 3)
    m = hc.maxima(cube, scale=3, limit=8)
    assert m.scale == 3 and 1 <= len(m.maxima) <= 8
    for x in m.maxima:
        np.testing.assert_allclose(x.xyz, xyz[x.point_index])
        assert idx[x.point_index] == x.input_index
    values = [x.value for x in m.maxima]
    assert values == sorted(values, reverse=True)


def test_list_and_iterate(hc: HKSClient, cube: str) -> None:
    page = hc.clouds(limit=1)
    assert len(page.data) == 1
    assert cube in {c.cloud_id for c in hc.iter_clouds(page_size=2)}


def test_render_png(hc: HKSClient, cube: str) -> None:
    from service.render import decode_png

    png = hc.render_png(cube, scale=2, width=200, height=150, azimuth=10, elevation=40)
    img = decode_png(png)
    assert img.shape == (150, 200, 3)
    assert (img != 255).any(axis=2).mean() > 0.05  # not blank


def test_analysis_endpoints_or_unavailable(hc: HKSClient, cube: str) -> None:
    """similar / similarity / segments: typed results where the server has them,
    EndpointUnavailable (404 from routing) or 501 where it does not yet."""
    for call in (
        lambda: hc.similar(cube, limit=3),
        lambda: hc.similarity(cube, cube),
        lambda: hc.segments(cube),
    ):
        try:
            out = call()
        except (E.EndpointUnavailable, E.NotImplementedOnServer, E.Conflict) as e:
            # 409: a cloud this small may have no global descriptor
            assert e.status in (404, 405, 409, 501) and e.problem.title
            # this server has every endpoint: only the missing descriptor may refuse
            assert e.status == 409 and e.type.endswith(":result-unavailable"), e.problem
        else:
            assert out.model_dump()
    # segments need no descriptor: always answered, and parsed in full
    # (tests/client/test_contract.py checks every method's answer field by field)
    seg = hc.segments(cube)
    assert len(seg.labels) == hc.cloud(cube).n_points and seg.segments


def test_errors_are_typed_problems(hc: HKSClient, cube: str) -> None:
    with pytest.raises(E.NotFound) as nf:
        hc.cloud("cld_00000000000000000000000000")
    assert not isinstance(nf.value, E.EndpointUnavailable)
    assert nf.value.status == 404 and nf.value.type.startswith("urn:hks:problem:")
    assert nf.value.exit_code == E.EXIT_NOT_FOUND
    with pytest.raises(E.InvalidInput) as bad:
        hc.maxima(cube, scale=10_000)
    assert "out of range" in (bad.value.detail or "")
    with pytest.raises(E.UnsupportedMediaType):
        hc.upload(b"\x89PNG\r\n\x1a\n" + b"\x00" * 64, filename="x.png")
    with pytest.raises(E.EndpointUnavailable):
        hc.request("GET", "/v1/nothing-here")


def test_not_ready_wait_timeout_and_failed_job(hc: HKSClient) -> None:
    created = hc.upload(
        ply_bytes(shapes.sphere(4000, seed=5)), filename="s.ply", params=FAST_PARAMS
    )
    with pytest.raises(E.WaitTimeout) as to:
        hc.wait(created.job_id, timeout=0)
    assert to.value.exit_code == E.EXIT_TIMEOUT
    try:
        hc.signature(created.cloud_id)
    except E.NotReady as e:
        assert e.job_status in ("queued", "running") and e.job_id == created.job_id
    hc.wait(created.job_id, timeout=120, poll=0.05)

    bad = hc.upload(ply_bytes(shapes.sphere(10, seed=1)), filename="tiny.ply")
    with pytest.raises(E.JobFailed) as failed:
        hc.wait(bad.job_id, timeout=60, poll=0.05)
    assert failed.value.code and failed.value.job.status == JobStatus.FAILED
    assert failed.value.exit_code == E.EXIT_JOB_FAILED


def test_upload_from_path_and_file_object(hc: HKSClient, tmp_path) -> None:  # type: ignore[no-untyped-def]
    data = ply_bytes(shapes.sphere(500, seed=9))
    path = tmp_path / "p.ply"
    path.write_bytes(data)
    a = hc.upload(path, name="from-path", idempotency_key="client-test-path")
    b = hc.upload(path, name="from-path", idempotency_key="client-test-path")
    assert a.cloud_id == b.cloud_id  # the key made the retry safe
    c = hc.upload(io.BytesIO(data), filename="p.ply")
    for job_id in (a.job_id, c.job_id):
        hc.wait(job_id, timeout=120, poll=0.05)


def test_unreachable_server_is_a_transport_error() -> None:
    with HKSClient("http://127.0.0.1:9", timeout=2) as hc, pytest.raises(E.TransportError):
        hc.health()


def test_api_key_header_and_non_json_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[httpx.Request] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        if request.url.path == "/healthz":
            return httpx.Response(200, json={"status": "ok"})
        if request.url.path == "/v1/jobs/job_x":
            return httpx.Response(
                401,
                json={
                    "type": "urn:hks:problem:unauthorized",
                    "title": "Unauthorized",
                    "status": 401,
                    "detail": "Missing API key.",
                },
                headers={"content-type": "application/problem+json"},
            )
        return httpx.Response(502, text="<html>Bad gateway</html>", headers={"retry-after": "3"})

    monkeypatch.setenv("HKS_API_KEY", "from-env")
    http = httpx.Client(base_url="http://hks.test", transport=httpx.MockTransport(handler))
    hc = HKSClient(http=http)
    assert hc.health().status == "ok"
    assert seen[-1].headers["x-api-key"] == "from-env"
    assert HKSClient(http=http, api_key="explicit").health().status == "ok"
    assert seen[-1].headers["x-api-key"] == "explicit"
    with pytest.raises(E.Unauthorized) as auth:
        hc.job("job_x")
    assert auth.value.detail == "Missing API key." and auth.value.exit_code == E.EXIT_AUTH
    with pytest.raises(E.ServerError) as gw:
        hc.cloud("cld_x")
    assert gw.value.status == 502 and gw.value.retry_after == 3.0
    assert "Bad gateway" in str(gw.value)


def test_scanner_formats_upload_end_to_end(hc: HKSClient, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A LAZ scan (written by laspy) is sniffed, stored and analysed like any other."""
    laspy = pytest.importorskip("laspy")
    pts = shapes.sphere(2000, seed=31) * 0.5 + np.array([651_000.0, 5_200_000.0, 310.0])
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([1e-5] * 3)
    header.offsets = np.floor(pts.min(axis=0))
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    path = tmp_path / "scan.laz"
    las.write(str(path))
    created = hc.upload(path, params=FAST_PARAMS)
    hc.wait(created.job_id, timeout=120, poll=0.05)
    meta = hc.cloud(created.cloud_id)
    assert meta.format == "laz" and meta.n_points_input == 2000
    xyz, idx = hc.points(created.cloud_id)
    np.testing.assert_allclose(xyz, pts[idx], atol=1e-5)
