"""The HTTP contract end to end: upload -> queue -> real worker -> stored results -> queries."""

from __future__ import annotations

import io
import itertools
import math

import numpy as np
import pytest
from service_testkit import OFFSET, Finished, analyse, ply_bytes, upload, wait_job

from api_schemas.jobs import STAGES


def _check_progress(f: Finished) -> None:
    """Progress never goes back within an attempt; stages come in pipeline order."""
    seen = [j for j in f.seen if j["status"] in ("running", "succeeded")]
    assert seen, f.seen
    for a, b in itertools.pairwise(seen):
        if a["attempts"] == b["attempts"]:
            assert b["progress"] >= a["progress"], (a, b)
    stages = [j["stage"] for j in seen if j["stage"]]
    order = [STAGES.index(s) for s in stages]
    assert order == sorted(order), stages
    assert f.job["progress"] == 1.0


@pytest.mark.parametrize("shape", ["sphere", "cube"])
def test_upload_runs_to_succeeded(shape: str, request: pytest.FixtureRequest) -> None:
    f: Finished = request.getfixturevalue(shape)
    job = f.job
    assert job["status"] == "succeeded"
    assert job["attempts"] == 1 and job["error"] is None
    assert job["cloud_id"] == f.cloud_id and job["worker"]
    assert job["created_at"] <= job["started_at"] <= job["finished_at"]
    _check_progress(f)


def test_progress_is_reported_while_running(client, env) -> None:
    from synthetic import shapes

    f = analyse(client, shapes.sphere(12000, seed=1), env=env)
    assert f.job["status"] == "succeeded"
    _check_progress(f)
    running = [j for j in f.seen if j["status"] == "running"]
    assert running, "never saw the job running"
    assert any(0 < j["progress"] < 1 for j in running), running


def test_upload_answers_202_with_location(client) -> None:
    from synthetic import shapes

    r = upload(client, ply_bytes(shapes.sphere(500, seed=2)))
    assert r.status_code == 202
    body = r.json()
    assert body["status"] == "queued"
    assert body["cloud_id"].startswith("cld_") and body["job_id"].startswith("job_")
    assert r.headers["location"] == f"/v1/jobs/{body['job_id']}"
    wait_job(client, body["job_id"])


def test_metadata_has_diagnostics(client, sphere: Finished) -> None:
    r = client.get(f"/v1/clouds/{sphere.cloud_id}")
    assert r.status_code == 200
    m = r.json()
    assert m["name"] == "sphere" and m["status"] == "succeeded" and m["format"] == "ply"
    assert m["n_points_input"] == 3000 and 2900 <= m["n_points"] <= 3000
    # bbox and offset are in the client's (offset) coordinates
    assert np.allclose(m["bbox"]["min"], OFFSET - 1, atol=0.05)
    assert np.allclose(m["bbox"]["max"], OFFSET + 1, atol=0.05)
    assert np.allclose(m["offset"], OFFSET, atol=0.1)
    assert m["spacing"] > 0
    assert m["params"]["n_eigenpairs"] == 30 and m["params"]["max_points"] is not None
    assert len(m["eigenvalues"]) == 30 and abs(m["eigenvalues"][0]) < 1e-6
    assert len(m["times"]) == 24
    d = m["diagnostics"]
    assert d["components"] == 1
    assert math.isclose(d["area"], 4 * math.pi, rel_tol=0.05)
    assert d["max_residual"] < 1e-5
    assert isinstance(d["warnings"], list)
    assert sum(m["extra"]["one_ring_maxima_per_scale"]) > 0


def test_signature_json_and_npy_have_shape_points_by_times(client, sphere: Finished) -> None:
    meta = client.get(f"/v1/clouds/{sphere.cloud_id}").json()
    n, T = meta["n_points"], len(meta["times"])
    r = client.get(f"/v1/clouds/{sphere.cloud_id}/signature")
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    s = r.json()
    values = np.array(s["values"])
    assert values.shape == (n, T)
    assert s["times"] == pytest.approx(meta["times"]) and s["scales"] == list(range(T))
    # the sphere's HKS is constant over the surface at every scale (within sampling noise)
    spread = values.std(axis=0) / values.mean(axis=0)
    assert spread[T // 2 :].max() < 0.1

    r = client.get(f"/v1/clouds/{sphere.cloud_id}/signature", params={"format": "npy"})
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-npy"
    full = np.load(io.BytesIO(r.content))
    assert full.shape == (n, T) and np.array_equal(full, values)

    r = client.get(f"/v1/clouds/{sphere.cloud_id}/signature", params={"scales": "0,5"})
    part = r.json()
    assert np.array_equal(np.array(part["values"]), values[:, [0, 5]])
    assert part["scales"] == [0, 5]
    r = client.get(
        f"/v1/clouds/{sphere.cloud_id}/signature", params={"scales": "0,5", "format": "npy"}
    )
    assert np.array_equal(np.load(io.BytesIO(r.content)), values[:, [0, 5]])

    # ?times= picks the nearest stored scale
    t3 = meta["times"][3] * 1.01
    r = client.get(f"/v1/clouds/{sphere.cloud_id}/signature", params={"times": str(t3)})
    assert r.json()["scales"] == [3]


def test_points_json_and_npy(client, sphere: Finished) -> None:
    meta = client.get(f"/v1/clouds/{sphere.cloud_id}").json()
    p = client.get(f"/v1/clouds/{sphere.cloud_id}/points").json()
    pts, idx = np.array(p["points"]), np.array(p["input_index"])
    assert pts.shape == (meta["n_points"], 3) and idx.shape == (meta["n_points"],)
    assert np.allclose(np.linalg.norm(pts - OFFSET, axis=1), 1.0, atol=1e-9)
    assert idx.min() >= 0 and idx.max() < 3000 and len(set(idx.tolist())) == len(idx)
    r = client.get(f"/v1/clouds/{sphere.cloud_id}/points", params={"format": "npy"})
    rec = np.load(io.BytesIO(r.content))
    assert np.array_equal(rec["xyz"], pts) and np.array_equal(rec["input_index"], idx)


def test_maxima_are_valid_points(client, cube: Finished) -> None:
    meta = client.get(f"/v1/clouds/{cube.cloud_id}").json()
    pts = np.array(client.get(f"/v1/clouds/{cube.cloud_id}/points").json()["points"])
    sig = np.load(
        io.BytesIO(
            client.get(f"/v1/clouds/{cube.cloud_id}/signature", params={"format": "npy"}).content
        )
    )
    T = len(meta["times"])
    r = client.get(f"/v1/clouds/{cube.cloud_id}/maxima")
    assert r.status_code == 200
    m = r.json()
    assert m["scale"] == T // 2 and m["kind"] == "one_ring"
    assert m["t"] == pytest.approx(meta["times"][T // 2])
    assert m["maxima"], m
    values = [x["value"] for x in m["maxima"]]
    assert values == sorted(values, reverse=True)
    for x in m["maxima"]:
        i = x["point_index"]
        assert 0 <= i < meta["n_points"] and 0 <= x["input_index"] < meta["n_points_input"]
        assert np.allclose(x["xyz"], pts[i]) and x["value"] == pytest.approx(sig[i, m["scale"]])
        assert x["persistence"] is None

    # the cube's corners carry the largest signature at a mid-to-large scale
    top = client.get(
        f"/v1/clouds/{cube.cloud_id}/maxima", params={"scale": T // 2, "limit": 8}
    ).json()["maxima"]
    assert len(top) <= 8
    corner_dist = [np.abs(np.abs(np.array(x["xyz"])) - 1).max() for x in top]
    assert min(corner_dist) < 0.3, top

    by_t = client.get(
        f"/v1/clouds/{cube.cloud_id}/maxima", params={"t": meta["times"][2] * 1.02, "limit": 3}
    ).json()
    assert by_t["scale"] == 2 and len(by_t["maxima"]) <= 3


def test_list_is_cursor_paginated(client) -> None:
    from synthetic import shapes

    mine = set()
    for seed in range(3):
        r = upload(client, ply_bytes(shapes.sphere(400, seed=seed)), name=f"page-{seed}")
        mine.add(r.json()["cloud_id"])
    got: list[str] = []
    cursor = None
    pages = 0
    while True:
        params = {"limit": 2, **({"cursor": cursor} if cursor else {})}
        page = client.get("/v1/clouds", params=params).json()
        assert len(page["data"]) <= 2
        got += [c["cloud_id"] for c in page["data"]]
        pages += 1
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert len(got) == len(set(got)), "a cloud appeared on two pages"
    assert mine <= set(got)
    assert got == sorted(got, reverse=True), "newest first"
    assert pages >= 2
    row = next(
        c
        for c in client.get("/v1/clouds", params={"limit": 500}).json()["data"]
        if c["cloud_id"] in mine
    )
    assert {"cloud_id", "name", "status", "job_id", "created_at", "n_points"} <= row.keys()


def test_delete_removes_records_and_files(client, env) -> None:
    from synthetic import shapes

    f = analyse(client, shapes.sphere(600, seed=5), env=env)
    assert f.job["status"] == "succeeded"
    d = env.data_dir / "clouds" / f.cloud_id
    assert (d / "results" / "signature.npy").is_file() and list(d.glob("input.*"))
    r = client.delete(f"/v1/clouds/{f.cloud_id}")
    assert r.status_code == 204
    assert not d.exists()
    assert client.get(f"/v1/clouds/{f.cloud_id}").status_code == 404
    assert client.get(f"/v1/jobs/{f.job_id}").status_code == 404
    assert client.get(f"/v1/clouds/{f.cloud_id}/signature").status_code == 404
    ids = [c["cloud_id"] for c in client.get("/v1/clouds", params={"limit": 500}).json()["data"]]
    assert f.cloud_id not in ids
    assert client.delete(f"/v1/clouds/{f.cloud_id}").status_code == 404


def test_idempotency_key_returns_the_same_job(client) -> None:
    from synthetic import shapes

    data = ply_bytes(shapes.sphere(500, seed=11))
    a = upload(client, data, headers={"Idempotency-Key": "scan-42"})
    b = upload(client, data, headers={"Idempotency-Key": "scan-42"})
    assert a.status_code == b.status_code == 202
    assert a.json()["job_id"] == b.json()["job_id"]
    assert a.json()["cloud_id"] == b.json()["cloud_id"]
    assert b.headers.get("idempotent-replayed") == "true"
    c = upload(client, data, headers={"Idempotency-Key": "scan-43"})
    assert c.json()["job_id"] != a.json()["job_id"]
    wait_job(client, a.json()["job_id"])
    wait_job(client, c.json()["job_id"])


def test_operations_endpoints(client) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["checks"] == {"redis": "ok", "store": "ok"}
    text = client.get("/metrics").text
    assert "hks_http_requests_total" in text and "hks_queue_depth" in text
    assert 'route="/v1/jobs/{job_id}"' in text
    assert client.get("/docs").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    for p in (
        "/v1/clouds",
        "/v1/clouds/{cloud_id}",
        "/v1/clouds/{cloud_id}/points",
        "/v1/clouds/{cloud_id}/signature",
        "/v1/clouds/{cloud_id}/maxima",
        "/v1/jobs/{job_id}",
        "/healthz",
        "/readyz",
        "/metrics",
    ):
        assert p in paths, p
    assert "multipart/form-data" in paths["/v1/clouds"]["post"]["requestBody"]["content"]
