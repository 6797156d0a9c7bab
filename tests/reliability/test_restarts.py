"""Restarts with real processes: redis-server killed between enqueue and claim, and
the API process killed during uploads.  (A work-horse SIGKILLed mid-eigensolve and a
whole worker SIGKILLed are in tests/worker/test_jobs_workers.py; bench/chaos.py
kills workers at random under load.)

Bounds stated and checked here: after Redis comes back, every job accepted
more than one second before the crash (AOF ``appendfsync everysec``) succeeds
within 120 s; every upload a client retried with its Idempotency-Key across an
API restart is accepted exactly once and succeeds within 180 s.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from make_corpus import FAST
from reltools import results_complete, start_api, start_workers, stop
from service_testkit import Env, assert_problem, ply_bytes, wait_job, worker_env

from jobs import keys, redis_server
from service.app import create_app
from service.settings import Settings
from synthetic import shapes

pytestmark = pytest.mark.slow


def _post(client: Any, data: bytes, **kw: Any) -> Any:
    return client.post(
        "/v1/clouds",
        files={"file": ("p.ply", data)},
        data={"params": json.dumps(FAST), **kw.pop("form", {})},
        **kw,
    )


def test_redis_killed_between_enqueue_and_claim(tmp_path: Path) -> None:
    rdir = tmp_path / "redis"
    port = redis_server.free_port()
    proc, url = redis_server.start(rdir, port)
    data_dir = tmp_path / "data"
    app = create_app(Settings(REDIS_URL=url, DATA_DIR=data_dir))
    workers = None
    try:
        with TestClient(app) as c:
            accepted = []
            for seed in range(3):  # no worker runs: they stay queued
                r = _post(c, ply_bytes(shapes.sphere(1500, seed=600 + seed)))
                assert r.status_code == 202, r.text
                accepted.append(r.json())
            time.sleep(1.5)  # older than one AOF fsync
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            # while Redis is down: 503 with Retry-After, never a 500
            r = _post(c, ply_bytes(shapes.sphere(500, seed=699)))
            assert_problem(r, 503)
            assert "retry-after" in r.headers
            proc, _ = redis_server.start(rdir, port)  # same dir: replays the AOF
            e = Env(redis_url=url, data_dir=data_dir, log_path=tmp_path / "w.log", redis=None)  # type: ignore[arg-type]
            workers = start_workers(1, worker_env(e), e.log_path)
            deadline = time.monotonic() + 120
            for a in accepted:
                while True:  # the app's pool reconnects on its own
                    r = c.get(f"/v1/jobs/{a['job_id']}")
                    if r.status_code == 200 and r.json()["status"] in ("succeeded", "failed"):
                        break
                    assert time.monotonic() < deadline, f"{r.text}\n{e.worker_log()}"
                    time.sleep(0.2)
                assert r.json()["status"] == "succeeded", r.json()
                assert results_complete(data_dir, a["cloud_id"]) is None
    finally:
        if workers is not None:
            stop(workers)
        stop(proc)


def test_api_killed_during_uploads(env: Env, workers: object, tmp_path: Path) -> None:
    port = redis_server.free_port()
    api_env = {**worker_env(env), "WORKERS": "0"}
    log = tmp_path / "api.log"
    api = start_api(port, api_env, log)
    base = f"http://127.0.0.1:{port}"
    n_clients, per_client = 3, 4
    outcome: dict[str, dict[str, Any]] = {}
    errors: list[str] = []
    lock = threading.Lock()

    def client(i: int) -> None:
        with httpx.Client(base_url=base, timeout=30) as h:
            for k in range(per_client):
                key = f"restart-{i}-{k}"
                data = ply_bytes(shapes.sphere(1200, seed=700 + 10 * i + k))
                deadline = time.monotonic() + 60
                while True:  # what a station does: retry with the same key
                    try:
                        r = _post(h, data, headers={"Idempotency-Key": key}, form={"name": key})
                        if r.status_code == 202:
                            with lock:
                                outcome[key] = r.json()
                            break
                        if r.status_code not in (409, 503):
                            errors.append(f"{key}: {r.status_code} {r.text}")
                            break
                    except httpx.TransportError:
                        pass
                    if time.monotonic() > deadline:
                        errors.append(f"{key}: not accepted in 60 s")
                        break
                    time.sleep(0.2)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(n_clients)]
    for t in threads:
        t.start()
    try:
        for _ in range(2):  # kill it twice, mid-stream
            time.sleep(0.8)
            stop(api, signal.SIGKILL)
            time.sleep(0.3)
            api = start_api(port, api_env, log)
        for t in threads:
            t.join(120)
        assert not errors, errors
        assert len(outcome) == n_clients * per_client
        with TestClient(create_app(Settings(REDIS_URL=env.redis_url, DATA_DIR=env.data_dir))) as c:
            for key, created in outcome.items():
                job, _ = wait_job(c, created["job_id"], env=env, timeout=180, poll=0.2)
                assert job["status"] == "succeeded", (key, job)
                assert results_complete(env.data_dir, created["cloud_id"]) is None
        # exactly one cloud per logical upload: no duplicate from the retries
        names: dict[str, int] = {}
        for raw in env.redis.zrange(keys.CLOUD_INDEX, 0, -1):
            cid = raw.decode()
            name = env.redis.hget(keys.cloud(cid), "name")
            if name and name.decode().startswith("restart-"):
                names[name.decode()] = names.get(name.decode(), 0) + 1
        dupes = {k: v for k, v in names.items() if v > 1}
        assert not dupes, dupes
    finally:
        stop(api)
