"""Expensive queries do not starve the probes (issue 13, item 8).

A real uvicorn (the API as ``make run`` starts it) over the session's Redis and
workers: 50 concurrent ``similar?mode=partial`` searches are bounded by the
heavy-query pool (the excess gets 503 + Retry-After at once, never a 500), and
``/healthz`` keeps answering within 100 ms at the 99th percentile throughout.
In-process (TestClient): the embedding survives a label PATCH, computed
segmentations are cached, and highlights are capped by ``?limit=``.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from reltools import start_api, stop
from service_testkit import Env, analyse, ply_bytes, worker_env

from jobs.redis_server import free_port
from service.routes import embedding, segments
from synthetic import shapes

PARAMS = {"n_eigenpairs": 40, "n_scales": 16}


def _library(base: str, n: int) -> list[str]:
    ids, jobs = [], []
    for k in range(n):
        pts = shapes.cube(1500, seed=70 + k) if k % 2 else shapes.sphere(1500, seed=70 + k)
        r = httpx.post(
            base + "/v1/clouds",
            files={"file": (f"p{k}.ply", ply_bytes(pts))},
            data={"params": json.dumps(PARAMS), "name": f"lib-{k}"},
            timeout=30,
        )
        assert r.status_code == 202, r.text
        ids.append(r.json()["cloud_id"])
        jobs.append(r.json()["job_id"])
    deadline = time.monotonic() + 240
    for j in jobs:
        while (st := httpx.get(f"{base}/v1/jobs/{j}", timeout=10).json()["status"]) in (
            "queued",
            "running",
        ):
            assert time.monotonic() < deadline
            time.sleep(0.2)
        assert st == "succeeded"
    return ids


@pytest.mark.slow
def test_probes_answer_under_a_flood_of_partial_searches(
    env: Env, workers: object, tmp_path: Path
) -> None:
    port = free_port()
    api = start_api(port, worker_env(env), tmp_path / "api.log")
    base = f"http://127.0.0.1:{port}"
    try:
        ids = _library(base, 6)
        # warm: the feature sets are read once per process
        r = httpx.get(f"{base}/v1/clouds/{ids[0]}/similar?mode=partial", timeout=60)
        assert r.status_code == 200, r.text
        statuses: list[int] = []
        retry_after: list[str | None] = []
        latencies: list[float] = []
        flood_done = threading.Event()

        def search(i: int) -> None:
            with httpx.Client(timeout=120) as c:
                r = c.get(f"{base}/v1/clouds/{ids[i % len(ids)]}/similar?mode=partial&limit=5")
                statuses.append(r.status_code)
                retry_after.append(r.headers.get("retry-after"))

        def probe() -> None:
            with httpx.Client(timeout=10) as c:
                while not flood_done.is_set():
                    t0 = time.perf_counter()
                    assert c.get(base + "/healthz").status_code == 200
                    latencies.append(time.perf_counter() - t0)
                    time.sleep(0.01)

        prober = threading.Thread(target=probe)
        prober.start()
        flood = [threading.Thread(target=search, args=(i,)) for i in range(50)]
        for t in flood:
            t.start()
        for t in flood:
            t.join(300)
        flood_done.set()
        prober.join(30)
        p99 = float(np.quantile(latencies, 0.99)) if latencies else float("inf")
        print(
            f"/healthz under 50 partial searches: p99 {p99 * 1000:.1f} ms over "
            f"{len(latencies)} probes; answers {sorted(set(statuses))}: "
            f"{statuses.count(200)} x 200, {statuses.count(503)} x 503"
        )
        assert p99 < 0.100, f"/healthz p99 {p99 * 1000:.0f} ms under the flood"
        assert len(statuses) == 50
        assert set(statuses) <= {200, 503}, statuses
        assert statuses.count(200) >= 2, statuses  # the pool did work
        assert statuses.count(503) >= 1, statuses  # and refused the excess at once
        assert all(ra for s, ra in zip(statuses, retry_after, strict=True) if s == 503)
        assert len(latencies) >= 20, latencies
        # the service is fine afterwards
        r = httpx.get(f"{base}/v1/clouds/{ids[1]}/similar?mode=partial", timeout=60)
        assert r.status_code == 200, r.text
    finally:
        stop(api)


def test_caches_and_caps(rclient: TestClient, env: Env) -> None:
    client = rclient
    f = analyse(client, shapes.cube(2000, seed=81), env=env, params=PARAMS, name="cached")
    assert f.job["status"] == "succeeded", f.job
    cid = f.cloud_id
    # highlights: at most ?limit= points, count says how many there were
    r = client.get(f"/v1/clouds/{cid}/highlights", params={"quantile": 1e-9, "limit": 5})
    assert r.status_code == 200, r.text
    body = r.json()
    assert len(body["points"]) == 5 and body["count"] > 1000
    values = [p["value"] for p in body["points"]]
    full = client.get(f"/v1/clouds/{cid}/highlights", params={"quantile": 0.999}).json()
    assert values == sorted(values, reverse=True)
    assert values[0] == full["points"][0]["value"]  # the best ones are kept
    assert client.get(f"/v1/clouds/{cid}/highlights?limit=100001").status_code == 422
    # segments computed on request: the second call is the cached one, same answer
    hits = segments._SEGMENTS.hits
    a = client.get(f"/v1/clouds/{cid}/segments", params={"n_segments": 4}).json()
    b = client.get(f"/v1/clouds/{cid}/segments", params={"n_segments": 4}).json()
    assert a == b and segments._SEGMENTS.hits == hits + 1
    # the embedding is kept across a label change (its coordinates do not depend
    # on labels), and the answer still shows the new label
    e1 = client.get("/v1/embedding")
    assert e1.status_code == 200, e1.text
    hits = embedding._EMBEDDINGS.hits
    assert client.patch(f"/v1/clouds/{cid}", json={"labels": ["box-x"]}).status_code == 200
    e2 = client.get("/v1/embedding").json()
    assert embedding._EMBEDDINGS.hits == hits + 1
    row = next(p for p in e2["points"] if p["cloud_id"] == cid)
    assert row["labels"] == ["box-x"]
    assert client.patch(f"/v1/clouds/{cid}", json={"labels": []}).status_code == 200
