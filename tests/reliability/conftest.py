"""Fixtures of the reliability tests: a real redis-server and real workers of their own
(``tests/fixtures/service_fixtures.py``), with an app configured for hostile input."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from service_fixtures import client, cube, env, live_url, settings, sphere, workers
from service_testkit import MAX_UPLOAD, Env

from service.app import create_app
from service.settings import Settings

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

# instances of this directory's own: one Redis, one supervisor of two workers
__all__ = ["client", "cube", "env", "live_url", "settings", "sphere", "workers"]

#: the point cap of these tests' app (a header declaring more is refused with 422)
MAX_POINTS = 200_000


@pytest.fixture(scope="session")
def rsettings(env: Env) -> Settings:
    return Settings(
        REDIS_URL=env.redis_url,
        DATA_DIR=env.data_dir,
        MAX_UPLOAD_BYTES=MAX_UPLOAD,
        MAX_POINTS=MAX_POINTS,
        JOB_RETRIES=1,
        # short, so that the corpus' hanging LAS header fails on time (see make_corpus)
        JOB_TIMEOUT_S=30,
    )


@pytest.fixture(scope="session")
def rclient(rsettings: Settings, workers: object) -> Iterator[TestClient]:
    with TestClient(create_app(rsettings)) as c:
        yield c
