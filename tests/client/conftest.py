"""Fixtures of the client tests: the service tests' real redis-server, real
workers and real app (tests/service/conftest.py), plus the app served by a real
uvicorn on a free port for the CLI (which speaks HTTP, not ASGI)."""

from __future__ import annotations

import importlib.util
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import uvicorn

_SERVICE_TESTS = Path(__file__).resolve().parents[1] / "service"
sys.path.insert(0, str(_SERVICE_TESTS))
_spec = importlib.util.spec_from_file_location(
    "hks_service_test_fixtures", _SERVICE_TESTS / "conftest.py"
)
assert _spec is not None and _spec.loader is not None
_fixtures = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_fixtures)

# these workers log JSON lines (LOG_FORMAT=json), which test_observability reads
_worker_env = _fixtures.worker_env
_fixtures.worker_env = lambda e: {**_worker_env(e), "LOG_FORMAT": "json"}

# re-exported: pytest finds fixtures by name in this module
env = _fixtures.env
workers = _fixtures.workers
settings = _fixtures.settings
client = _fixtures.client


@pytest.fixture(scope="session")
def live_url(settings, workers) -> Iterator[str]:  # type: ignore[no-untyped-def]
    """The real app behind a real uvicorn in a thread: ``http://127.0.0.1:<port>``."""
    from service.app import create_app

    config = uvicorn.Config(
        create_app(settings), host="127.0.0.1", port=0, log_level="warning", lifespan="on"
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            pytest.fail("uvicorn did not start", pytrace=False)
        time.sleep(0.05)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(10)
