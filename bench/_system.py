"""Helpers for the benches that run the whole system (API over real HTTP)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]


def wait_ready(base: str, proc: subprocess.Popen[bytes], timeout: float = 60) -> None:
    """Poll ``base/readyz`` until it answers 200; fail if ``proc`` exits first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError("uvicorn exited")
        try:
            if httpx.get(base + "/readyz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise TimeoutError("service did not become ready")


@contextmanager
def running_system(tmp: Path, workers: int = 1) -> Iterator[str]:
    """A private Redis, ``workers`` worker processes and the API over HTTP, with
    DATA_DIR and the logs under ``tmp``; yields the base URL and stops them all."""
    from jobs import redis_server  # here: a bench sets its thread variables first
    from service.run import api_command

    redis_proc, url = redis_server.start(tmp / "redis")
    port = redis_server.free_port()
    env = {**os.environ, "REDIS_URL": url, "DATA_DIR": str(tmp / "data"), "WORKERS": "1"}
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "worker.main", "--workers", str(workers)],
            cwd=REPO,
            env=env,
            stdout=open(tmp / "worker.log", "wb"),  # noqa: SIM115
            stderr=subprocess.STDOUT,
        ),
        subprocess.Popen(
            api_command("127.0.0.1", port),
            cwd=REPO,
            env=env,
            stdout=open(tmp / "http.log", "wb"),  # noqa: SIM115
            stderr=subprocess.STDOUT,
        ),
    ]
    base = f"http://127.0.0.1:{port}"
    try:
        wait_ready(base, procs[1])
        yield base
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(60)
        redis_proc.terminate()
        redis_proc.wait(10)
