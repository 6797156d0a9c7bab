"""``python -m service.run`` (what ``make run`` runs): private Redis, workers, uvicorn;
one upload end to end over real HTTP; SIGTERM stops everything."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import httpx
import pytest
from service_testkit import FAST_PARAMS, ply_bytes, start_service_run, wait_ready

from jobs.redis_server import free_port
from synthetic import shapes

REPO = Path(__file__).resolve().parents[2]


def _port_open(port: int) -> bool:
    import socket

    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.mark.slow
def test_run_starts_everything_and_stops_on_sigterm(tmp_path: Path) -> None:
    port, redis_port = free_port(), free_port()
    proc, log = start_service_run(tmp_path, port, redis_port)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        wait_ready(base, proc, log)
        r = httpx.post(
            base + "/v1/clouds",
            files={"file": ("s.ply", ply_bytes(shapes.sphere(1500)))},
            data={"params": json.dumps(FAST_PARAMS)},
            timeout=10,
        )
        assert r.status_code == 202, r.text
        job_url = base + r.headers["location"]
        while (job := httpx.get(job_url, timeout=5).json())["status"] not in (
            "succeeded",
            "failed",
        ):
            assert time.monotonic() < deadline + 60, log.read_text()
            time.sleep(0.1)
        assert job["status"] == "succeeded", job
        text = log.read_text()
        assert f"redis: redis://127.0.0.1:{redis_port}/0" in text
        assert "workers: 1" in text and f"http://127.0.0.1:{port}" in text
    finally:
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(60)
    assert code == 0, log.read_text()
    assert not _port_open(port) and not _port_open(redis_port), "a child outlived run"
    assert (tmp_path / "var" / "redis" / "appendonlydir").is_dir(), "Redis AOF not enabled"
    assert (tmp_path / "var" / "clouds").is_dir()
