"""Helpers of the service tests (plain functions; fixtures are in conftest.py)."""

from __future__ import annotations

import io
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from fastapi.testclient import TestClient
from redis import Redis

from hks.io import write_ply

#: small analyses keep the suite fast; the contract does not depend on size
FAST_PARAMS = {"n_eigenpairs": 30, "n_scales": 24}
MAX_UPLOAD = 2 * 2**20
#: the sphere is moved far from the origin, as scanner coordinates are
OFFSET = np.array([1000.0, -250.0, 42.0])


@dataclass
class Env:
    redis_url: str
    data_dir: Path
    log_path: Path
    redis: Redis
    extra: dict[str, Any] = field(default_factory=dict)

    def worker_log(self, lines: int = 60) -> str:
        if not self.log_path.exists():
            return "(no worker log)"
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])


def worker_env(e: Env) -> dict[str, str]:
    return {
        **os.environ,
        "REDIS_URL": e.redis_url,
        "DATA_DIR": str(e.data_dir),
        # quick maintenance and a short heartbeat slack, so that a job whose
        # worker is killed is found abandoned in seconds rather than minutes
        "WORKER_MAINTENANCE_S": "2",
        "WORKER_MONITOR_S": "1",
        "WORKER_HEARTBEAT_SLACK_S": "5",
        "PYTHONUNBUFFERED": "1",
    }


def ply_bytes(points: np.ndarray) -> bytes:
    buf = io.BytesIO()
    write_ply(buf, points)
    return buf.getvalue()


def upload(
    client: TestClient,
    data: bytes,
    *,
    filename: str = "part.ply",
    params: dict[str, Any] | None = None,
    name: str | None = None,
    headers: dict[str, str] | None = None,
    labels: str | None = None,
) -> Any:
    form: dict[str, str] = {"params": json.dumps(FAST_PARAMS if params is None else params)}
    if name is not None:
        form["name"] = name
    if labels is not None:
        form["labels"] = labels
    return client.post(
        "/v1/clouds", files={"file": (filename, data)}, data=form, headers=headers or {}
    )


@dataclass
class Finished:
    cloud_id: str
    job_id: str
    job: dict[str, Any]
    seen: list[dict[str, Any]]


def wait_job(
    client: TestClient,
    job_id: str,
    *,
    timeout: float = 90.0,
    poll: float = 0.01,
    until: Callable[[dict[str, Any]], bool] | None = None,
    env: Env | None = None,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Poll a job until it is terminal (or ``until`` holds); returns it and every poll."""
    seen: list[dict[str, Any]] = []
    deadline = time.monotonic() + timeout
    done = until or (lambda j: j["status"] in ("succeeded", "failed", "canceled"))
    while True:
        r = client.get(f"/v1/jobs/{job_id}")
        assert r.status_code == 200, r.text
        job = r.json()
        seen.append(job)
        if done(job):
            return job, seen
        if time.monotonic() > deadline:
            log = env.worker_log() if env else ""
            raise AssertionError(
                f"job {job_id} still {job['status']} after {timeout}s: {job}\n{log}"
            )
        time.sleep(poll)


def analyse(
    client: TestClient,
    points: np.ndarray,
    *,
    env: Env | None = None,
    params: dict[str, Any] | None = None,
    name: str | None = None,
) -> Finished:
    r = upload(client, ply_bytes(points), params=params, name=name)
    assert r.status_code == 202, r.text
    body = r.json()
    job, seen = wait_job(client, body["job_id"], env=env)
    return Finished(body["cloud_id"], body["job_id"], job, seen)


def assert_problem(r: Any, status: int) -> dict[str, Any]:
    """The response is an RFC 9457 problem with ``status``."""
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    body = r.json()
    assert {"type", "title", "status", "detail"} <= body.keys(), body
    assert body["status"] == status
    assert isinstance(body["detail"], str) and body["detail"]
    return body
