"""Fixtures of the reliability tests: the service tests' real redis-server and real
workers (``tests/service/conftest.py``), with an app configured for hostile input."""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "service"))

_spec = importlib.util.spec_from_file_location(
    "_service_conftest", HERE.parent / "service" / "conftest.py"
)
assert _spec is not None and _spec.loader is not None
_svc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_svc)

# the same session fixtures: one Redis, one supervisor of two workers
env = _svc.env
workers = _svc.workers

from service_testkit import MAX_UPLOAD, Env  # noqa: E402

from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402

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
