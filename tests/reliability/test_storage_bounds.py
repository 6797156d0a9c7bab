"""Bounded storage (issue 13, item 7), with a Redis and a worker of this module's own
(their settings differ from the session's: a tenant policy, a 1 s maintenance pass,
a 1 s sweeper grace):

* retention per tenant (keep the N newest, keep N days), pinned clouds kept, run
  by the workers' maintenance pass;
* per-tenant quotas: 507 with a problem saying which and how much;
* the orphan sweeper: cloud directories without a record, ``.deleted-*``,
  ``.results-*`` staging, stale ``uploads/*.part``;
* a full Redis (``maxmemory`` reached, noeviction): uploads and label changes get
  503 + Retry-After, never 500, and the jobs accepted before still all end
  ``succeeded`` once memory frees (the worker waits instead of dying or failing).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from make_corpus import FAST
from redis import Redis
from reltools import start_workers, stop
from service_testkit import Env, assert_problem, ply_bytes, wait_job, worker_env

from jobs import redis_server
from service.app import create_app
from service.auth import hash_key
from service.settings import Settings
from synthetic import shapes

pytestmark = pytest.mark.slow

POLICY = (
    "ret:keep_clouds=2;old:keep_days=0.00012;quota:max_clouds=2;bytes:max_bytes=60000;"
    "parts:max_clouds=2"
)
KEYS = {t: f"key-{t}" for t in ("ret", "old", "quota", "bytes", "plain", "parts")}
ENTRIES = ",".join(f"st-{t}:{hash_key(k)}:{t}:station" for t, k in KEYS.items())


@pytest.fixture(scope="module")
def own(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Env, Any]]:
    root = tmp_path_factory.mktemp("storage-bounds")
    proc, url = redis_server.start(root / "redis", maxmemory="64mb")
    e = Env(
        redis_url=url, data_dir=root / "data", log_path=root / "w.log", redis=Redis.from_url(url)
    )
    wenv = {
        **worker_env(e),
        "WORKER_MAINTENANCE_S": "1",
        "SWEEP_GRACE_S": "1",
        "TENANT_POLICY": POLICY,
    }
    workers = start_workers(1, wenv, e.log_path)
    try:
        yield e, workers
    finally:
        stop(workers)
        e.redis.close()
        proc.kill()
        proc.wait(10)


@pytest.fixture(scope="module")
def c(own: tuple[Env, Any]) -> Iterator[TestClient]:
    e, _ = own
    s = Settings(
        REDIS_URL=e.redis_url,
        DATA_DIR=e.data_dir,
        API_KEYS=ENTRIES,
        TENANT_POLICY=POLICY,
        JOB_RETRIES=1,
    )
    with TestClient(create_app(s)) as client:
        yield client


def _up(c: TestClient, tenant: str, seed: int, n: int = 800, **headers: str) -> Any:
    return c.post(
        "/v1/clouds",
        files={"file": ("p.ply", ply_bytes(shapes.sphere(n, seed=seed)))},
        data={"params": json.dumps(FAST)},
        headers={"X-API-Key": KEYS[tenant], **headers},
    )


def _done(c: TestClient, tenant: str, job_id: str, env: Env) -> dict[str, Any]:
    c.headers["X-API-Key"] = KEYS[tenant]
    try:
        return wait_job(c, job_id, timeout=120, poll=0.1, env=env)[0]
    finally:
        del c.headers["X-API-Key"]


def _until(cond: Any, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.2)


def test_retention_keeps_the_newest_and_the_pinned(c: TestClient, own: tuple[Env, Any]) -> None:
    env, _ = own
    h = {"X-API-Key": KEYS["ret"]}
    made = []
    for seed in range(4):  # one after the other: created_at orders them
        r = _up(c, "ret", 300 + seed)
        assert r.status_code == 202, r.text
        made.append(r.json())
        assert _done(c, "ret", r.json()["job_id"], env)["status"] == "succeeded"
        if seed == 0:  # the oldest is a reference of the library: pinned
            p = c.patch(f"/v1/clouds/{r.json()['cloud_id']}", json={"pinned": True}, headers=h)
            assert p.status_code == 200 and p.json()["pinned"] is True, p.text
    ids = [m["cloud_id"] for m in made]

    def listed() -> set[str]:
        return {x["cloud_id"] for x in c.get("/v1/clouds", headers=h).json()["data"]}

    # keep_clouds=2: the two newest unpinned ones and the pinned one stay
    _until(lambda: listed() == {ids[0], ids[2], ids[3]}, 30, f"retention: {listed()}")
    assert_problem(c.get(f"/v1/clouds/{ids[1]}", headers=h), 404)
    assert not (env.data_dir / "clouds" / ids[1]).exists()
    assert c.get(f"/v1/clouds/{ids[0]}", headers=h).json()["pinned"] is True
    # another tenant without a policy keeps everything
    r = _up(c, "plain", 399)
    assert _done(c, "plain", r.json()["job_id"], env)["status"] == "succeeded"
    # keep_days (here ~10 s): an old enough cloud goes, the plain tenant's stays.
    # Its age runs from the upload, and the sweep takes it as soon as its job has
    # ended: at ~2 s a job slowed by a loaded machine was swept before the poll
    # below saw it succeed (404 on the job)
    o = _up(c, "old", 398)
    assert _done(c, "old", o.json()["job_id"], env)["status"] == "succeeded"
    _until(
        lambda: (
            c.get(
                f"/v1/clouds/{o.json()['cloud_id']}", headers={"X-API-Key": KEYS["old"]}
            ).status_code
            == 404
        ),
        60,
        "keep_days did not expire the cloud",
    )
    assert (
        c.get(
            f"/v1/clouds/{r.json()['cloud_id']}", headers={"X-API-Key": KEYS["plain"]}
        ).status_code
        == 200
    )


def test_quotas_answer_507(c: TestClient, own: tuple[Env, Any]) -> None:
    env, _ = own
    for seed in range(2):
        r = _up(c, "quota", 310 + seed)
        assert r.status_code == 202, r.text
    body = assert_problem(_up(c, "quota", 312), 507)
    assert body["type"].endswith("storage-quota-exceeded") and body["quota"] == "clouds"
    assert "quota" in body["detail"] and body["limit"] == 2
    # another tenant is not affected
    assert _up(c, "plain", 313).status_code == 202
    # bytes: 60 kB; a 2,000-point PLY (~50 kB) fits once, the next is refused
    first = _up(c, "bytes", 314, n=2000)
    assert first.status_code == 202, first.text
    assert _done(c, "bytes", first.json()["job_id"], env)["status"] == "succeeded"
    body = assert_problem(_up(c, "bytes", 315, n=2000), 507)
    assert body["quota"] == "bytes" and body["limit"] == 60000
    # an Idempotency-Key does not get around it
    body = assert_problem(_up(c, "bytes", 315, n=2000, **{"Idempotency-Key": "fresh-1"}), 507)
    assert body["quota"] == "bytes"
    # deleting frees the quota
    cid = first.json()["cloud_id"]
    assert c.delete(f"/v1/clouds/{cid}", headers={"X-API-Key": KEYS["bytes"]}).status_code == 204
    assert _up(c, "bytes", 316, n=2000).status_code == 202


def test_parts_of_a_split_scan_count_against_the_quota(c: TestClient, own: tuple[Env, Any]) -> None:
    """keep_parts=separate: each part is a cloud of the tenant; a scan whose parts would
    take it over its quota fails with the reason, and makes no part."""
    from jobs import ids

    env, _ = own
    two = np.vstack(
        [shapes.sphere(1500, seed=501), shapes.sphere(1200, seed=502) + np.array([5.0, 0, 0])]
    )
    r = c.post(
        "/v1/clouds",
        files={"file": ("two.ply", ply_bytes(two))},
        data={"params": json.dumps({**FAST, "keep_parts": "separate"})},
        headers={"X-API-Key": KEYS["parts"]},
    )
    assert r.status_code == 202, r.text  # the scan itself is one cloud: within the quota
    job = _done(c, "parts", r.json()["job_id"], env)
    assert job["status"] == "failed" and job["error"]["code"] == "quota_exceeded", job
    assert "quota of 2 clouds" in job["error"]["detail"], job
    for i in (0, 1):
        part_id, _ = ids.part_ids(r.json()["cloud_id"], i)
        assert not env.redis.exists(f"hks:cloud:{part_id}")
        assert not (env.data_dir / "clouds" / part_id).exists()


def test_sweeper_removes_orphans(c: TestClient, own: tuple[Env, Any]) -> None:
    env, _ = own
    r = _up(c, "plain", 320)
    assert _done(c, "plain", r.json()["job_id"], env)["status"] == "succeeded"
    live = env.data_dir / "clouds" / r.json()["cloud_id"]
    clouds, uploads = env.data_dir / "clouds", env.data_dir / "uploads"
    orphans = [
        clouds / "cld_01a200000000000000dead",  # a directory no record owns
        clouds / ".deleted-cld_x-123",  # a delete killed before its rmtree
        live / ".results-0123abcd",  # an attempt killed while storing
    ]
    for d in orphans:
        d.mkdir(parents=True)
        (d / "x.npy").write_bytes(b"0" * 1000)
    part = uploads / "abandoned.part"
    part.write_bytes(b"1" * 1000)
    old = time.time() - 7200
    for p in [*orphans, part]:
        os.utime(p, (old, old))
    fresh = uploads / "in-progress.part"  # a live upload: recent, kept
    fresh.write_bytes(b"2")
    _until(lambda: not any(p.exists() for p in [*orphans, part]), 30, "orphans not swept")
    assert fresh.exists()
    assert (live / "results" / "signature.npy").is_file()  # the live cloud is intact
    assert (
        c.get(
            f"/v1/clouds/{r.json()['cloud_id']}/signature?scales=0",
            headers={"X-API-Key": KEYS["plain"]},
        ).status_code
        == 200
    )
    fresh.unlink()


def test_full_redis_is_503_and_loses_no_accepted_job(c: TestClient, own: tuple[Env, Any]) -> None:
    env, _ = own
    h = {"X-API-Key": KEYS["plain"]}
    accepted = []
    for seed in range(4):
        r = _up(c, "plain", 330 + seed, n=3000)
        assert r.status_code == 202, r.text
        accepted.append(r.json())
    # the first one is running: Redis fills up under it
    c.headers.update(h)
    try:
        wait_job(c, accepted[0]["job_id"], until=lambda j: j["status"] != "queued", env=env)
    finally:
        c.headers.pop("X-API-Key")
    env.redis.config_set("maxmemory", "1mb")  # far below what it holds: every write refused
    try:
        time.sleep(0.5)
        for _ in range(2):
            r = _up(c, "plain", 340)
            body = assert_problem(r, 503)
            assert body["type"].endswith("store-full") and int(r.headers["retry-after"]) > 0
        r = c.patch(f"/v1/clouds/{accepted[1]['cloud_id']}", json={"labels": ["x"]}, headers=h)
        assert_problem(r, 503)
        assert "retry-after" in r.headers
        assert c.get("/readyz").status_code == 503  # not ready for writes: honest
        # reads still work
        assert c.get(f"/v1/jobs/{accepted[0]['job_id']}", headers=h).status_code == 200
        time.sleep(4)  # the running job finishes its computation meanwhile
    finally:
        env.redis.config_set("maxmemory", "64mb")
    for a in accepted:
        job = _done(c, "plain", a["job_id"], env)
        assert job["status"] == "succeeded", f"{job}\n{env.worker_log()}"
    assert c.get("/readyz").status_code == 200
    # with the headroom check (default 0.9 of maxmemory) uploads are refused
    # before Redis is full at all
    used = int(env.redis.info("memory")["used_memory"])
    env.redis.config_set("maxmemory", str(int(used / 0.95)))  # 95 % used
    try:
        time.sleep(1.1)  # the API reads the memory figures once a second
        r = _up(c, "plain", 341)
        body = assert_problem(r, 503)
        assert "nearly full" in body["detail"]
    finally:
        env.redis.config_set("maxmemory", "64mb")
