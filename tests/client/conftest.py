"""Fixtures of the client tests: the integration fixtures of
``tests/fixtures/service_fixtures.py`` (real redis-server, real workers, the real app
and ``live_url``, the app behind a real uvicorn for the CLI, which speaks HTTP, not
ASGI), with instances of this directory's own, whose workers log JSON lines (which
test_observability reads)."""

from __future__ import annotations

import pytest
from service_fixtures import client, cube, env, live_url, settings, sphere, workers

__all__ = ["client", "cube", "env", "live_url", "settings", "sphere", "workers"]


@pytest.fixture(scope="session")
def worker_log_format() -> str:
    return "json"
