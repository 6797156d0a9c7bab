"""Fixtures of the service tests: a real redis-server, real worker processes, the real app.

One Redis and one worker supervisor (two workers) serve the whole session, as
``make run`` would run them; each test makes its own clouds.  The workers' log
is ``<tmp>/workers.log``; ``worker_log()`` returns its tail for assertion
messages.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from redis import Redis
from rq import Worker
from service_testkit import MAX_UPLOAD, OFFSET, Env, Finished, analyse, worker_env

from jobs import redis_server
from service.app import create_app
from service.settings import Settings
from synthetic import shapes

REPO = Path(__file__).resolve().parents[2]
N_WORKERS = 2


@pytest.fixture(scope="session")
def env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Env]:
    if shutil.which("redis-server") is None:
        pytest.fail(
            "redis-server is not installed: the service tests need a real one "
            "(`make setup` installs it; or apt-get install redis-server)",
            pytrace=False,
        )
    root = tmp_path_factory.mktemp("hks-service")
    proc, url = redis_server.start(root / "redis")
    e = Env(
        redis_url=url,
        data_dir=root / "data",
        log_path=root / "workers.log",
        redis=Redis.from_url(url),
    )
    try:
        yield e
    finally:
        e.redis.close()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.fixture(scope="session")
def workers(env: Env) -> Iterator[subprocess.Popen[bytes]]:
    """``python -m worker.main --workers 2``, as make run starts it."""
    log = open(env.log_path, "ab")  # noqa: SIM115 (closed at teardown)
    proc = subprocess.Popen(
        [sys.executable, "-m", "worker.main", "--workers", str(N_WORKERS), "--grace", "2"],
        cwd=REPO,
        env=worker_env(env),
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    env.extra["workers"] = proc
    deadline = time.monotonic() + 60
    while Worker.count(connection=env.redis) < N_WORKERS:
        if proc.poll() is not None or time.monotonic() > deadline:
            pytest.fail(f"workers did not start:\n{env.worker_log()}", pytrace=False)
        time.sleep(0.1)
    try:
        yield proc
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


@pytest.fixture(scope="session")
def settings(env: Env) -> Settings:
    return Settings(
        REDIS_URL=env.redis_url,
        DATA_DIR=env.data_dir,
        MAX_UPLOAD_BYTES=MAX_UPLOAD,
        JOB_RETRIES=1,
        JOB_TIMEOUT_S=300,
    )


@pytest.fixture(scope="session")
def client(settings: Settings, workers: subprocess.Popen[bytes]) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture(scope="session")
def sphere(client: TestClient, env: Env) -> Finished:
    f = analyse(client, shapes.sphere(3000, seed=7) + OFFSET, env=env, name="sphere")
    assert f.job["status"] == "succeeded", f"{f.job}\n{env.worker_log()}"
    return f


@pytest.fixture(scope="session")
def cube(client: TestClient, env: Env) -> Finished:
    f = analyse(client, shapes.cube(3000, seed=3), env=env, name="cube")
    assert f.job["status"] == "succeeded", f"{f.job}\n{env.worker_log()}"
    return f
