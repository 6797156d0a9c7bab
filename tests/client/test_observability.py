"""Metrics (stage durations, failures by reason, queue depth, HTTP latency) and
structured JSON logs with job and cloud ids."""

from __future__ import annotations

import io
import json
import logging
import re

from service_testkit import FAST_PARAMS, analyse, ply_bytes, upload, wait_job

from jobs.log_config import (
    ContextFilter,
    JsonFormatter,
    clear_log_context,
    log_context,
    set_log_context,
)
from synthetic import shapes


def _samples(text: str, name: str) -> dict[str, float]:
    out = {}
    for line in text.splitlines():
        if line.startswith(name):
            key, _, value = line.rpartition(" ")
            out[key] = float(value)
    return out


def test_job_metrics_are_exported(client, env) -> None:  # type: ignore[no-untyped-def]
    ok = analyse(client, shapes.sphere(2000, seed=21), env=env, params=FAST_PARAMS)
    assert ok.job["status"] == "succeeded"
    r = upload(client, ply_bytes(shapes.sphere(10, seed=2)))  # too few points
    bad, _ = wait_job(client, r.json()["job_id"])
    assert bad["status"] == "failed"
    reason = bad["error"]["code"]

    text = client.get("/metrics").text
    stage = _samples(text, "hks_job_stage_duration_seconds_count")
    for s in ("reading", "cleaning", "laplacian", "eigensolve", "signature", "storing"):
        assert stage.get(f'hks_job_stage_duration_seconds_count{{stage="{s}"}}', 0) >= 1, stage
    buckets = _samples(text, "hks_job_stage_duration_seconds_bucket")
    inf = buckets['hks_job_stage_duration_seconds_bucket{le="+Inf",stage="eigensolve"}']
    assert inf == stage['hks_job_stage_duration_seconds_count{stage="eigensolve"}']
    fails = _samples(text, "hks_job_failures_total")
    assert fails.get(f'hks_job_failures_total{{reason="{reason}"}}', 0) >= 1, fails
    done = _samples(text, "hks_jobs_finished_total")
    assert done.get('hks_jobs_finished_total{status="succeeded"}', 0) >= 1, done
    assert re.search(r"^hks_queue_depth \d", text, re.M)
    lat = _samples(text, "hks_http_request_duration_seconds_count")
    assert any('route="/v1/jobs/{job_id}"' in k for k in lat), lat


def test_worker_logs_are_json_with_job_and_cloud_ids(client, env) -> None:  # type: ignore[no-untyped-def]
    r = upload(client, ply_bytes(shapes.sphere(10, seed=3)))
    body = r.json()
    wait_job(client, body["job_id"])
    lines = [ln for ln in env.log_path.read_text().splitlines() if ln.startswith("{")]
    records = [json.loads(ln) for ln in lines]
    mine = [x for x in records if x.get("job_id") == body["job_id"]]
    assert mine, env.worker_log()
    assert all(x["cloud_id"] == body["cloud_id"] for x in mine)
    assert any(x["level"] == "warning" and "failed" in x["msg"] for x in mine)
    assert {"ts", "level", "logger", "msg", "process", "component"} <= mine[0].keys()


def test_json_formatter_and_context() -> None:
    buf = io.StringIO()
    handler = logging.StreamHandler(buf)
    handler.setFormatter(JsonFormatter("api"))
    handler.addFilter(ContextFilter())
    lg = logging.getLogger("hks.test.logging")
    lg.addHandler(handler)
    lg.propagate = False
    try:
        with log_context(job_id="job_a", cloud_id="cld_a"):
            lg.warning("inside %d", 1)
        lg.warning("outside", extra={"cloud_id": "cld_b"})
        set_log_context(job_id="job_c")
        lg.error("set")
    finally:
        lg.removeHandler(handler)
        clear_log_context()
    a, b, c = (json.loads(x) for x in buf.getvalue().splitlines())
    assert a["msg"] == "inside 1" and a["job_id"] == "job_a" and a["cloud_id"] == "cld_a"
    assert a["component"] == "api" and a["level"] == "warning"
    assert b["cloud_id"] == "cld_b" and "job_id" not in b
    assert c["job_id"] == "job_c" and c["level"] == "error"


def test_request_logs_carry_the_ids_of_the_path(client, caplog) -> None:  # type: ignore[no-untyped-def]
    import asyncio

    from service.log_context import LogContextMiddleware

    seen: list[dict[str, object]] = []

    async def app(scope, receive, send) -> None:  # type: ignore[no-untyped-def]
        rec = logging.LogRecord("t", logging.INFO, __file__, 1, "handled", None, None)
        ContextFilter().filter(rec)
        seen.append({"job_id": getattr(rec, "job_id", None), "cloud": rec.__dict__.get("cloud_id")})

    mw = LogContextMiddleware(app)
    path = "/v1/clouds/cld_01abc/maxima"
    asyncio.run(mw({"type": "http", "path": path}, None, None))
    asyncio.run(mw({"type": "http", "path": "/v1/jobs/job_01xyz"}, None, None))
    assert seen == [{"job_id": None, "cloud": "cld_01abc"}, {"job_id": "job_01xyz", "cloud": None}]
    assert client.get("/healthz").status_code == 200  # the app runs with the middleware
