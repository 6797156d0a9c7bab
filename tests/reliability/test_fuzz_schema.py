"""Schema fuzzing of /openapi.json with schemathesis: no 5xx, and every response
conforms to the schema (status code documented, content type, body shape).

Runs in-process over ASGI against the real app and a real redis-server of its
own (no workers: fuzzed uploads just queue).  ``HKS_FUZZ_EXAMPLES`` sets the
examples per operation (default 25, which keeps this well under 2 minutes).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings

schemathesis = pytest.importorskip("schemathesis")

from schemathesis import checks  # noqa: E402

from jobs import redis_server  # noqa: E402
from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402

pytestmark = pytest.mark.slow

EXAMPLES = int(os.environ.get("HKS_FUZZ_EXAMPLES", "25"))
_state: dict[str, object] = {}


def _app() -> object:
    if "app" not in _state:
        import tempfile

        root = Path(tempfile.mkdtemp(prefix="hks-fuzz-"))
        proc, url = redis_server.start(root / "redis")
        _state["redis"] = proc
        _state["app"] = create_app(
            Settings(REDIS_URL=url, DATA_DIR=root / "data", MAX_UPLOAD_BYTES=2**20)
        )
    return _state["app"]


@pytest.fixture(scope="module", autouse=True)
def _stop_redis() -> Iterator[None]:
    yield
    proc = _state.pop("redis", None)
    if proc is not None:
        proc.terminate()  # type: ignore[attr-defined]
        proc.wait(10)  # type: ignore[attr-defined]  # reaped, not left to the GC


CHECKS = [
    checks.not_a_server_error,
    checks.status_code_conformance,
    checks.content_type_conformance,
    checks.response_schema_conformance,
]


def checks_for(path: str) -> list[Any]:
    """schemathesis 4.32 rejects the (valid OpenAPI 3.1) ``prefixItems`` of a nested
    fixed-length tuple (``Points.points``: list of (x, y, z)) as "Invalid Schema
    Object"; that operation's bodies are checked for everything but their shape."""
    if path.endswith("/points"):
        return [c for c in CHECKS if c is not checks.response_schema_conformance]
    return CHECKS


def _fuzz(op: Any, path_parameters: dict[str, str] | None = None) -> None:
    chosen = checks_for(op.path)

    @given(case=op.as_strategy())
    @settings(
        max_examples=EXAMPLES,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        derandomize=True,
        database=None,
    )
    def run(case: Any) -> None:
        if path_parameters:
            case.path_parameters = {**(case.path_parameters or {}), **path_parameters}
        case.call_and_validate(checks=chosen)

    run()


def test_no_5xx_and_responses_conform() -> None:
    schema = schemathesis.openapi.from_asgi("/openapi.json", _app())
    failures: dict[str, str] = {}
    n_ops = 0
    for result in schema.get_all_operations():
        op = result.ok()
        n_ops += 1

        try:
            _fuzz(op)
        except Exception as e:  # one operation's failure must not hide the others'
            failures[op.label] = str(e)[:2000]
    assert n_ops >= 8
    assert not failures, "\n\n".join(f"{k}:\n{v}" for k, v in failures.items())


def test_result_queries_of_a_real_cloud_conform(env: Any, workers: Any) -> None:
    """The GET operations on a cloud, fuzzed in their query parameters against a
    cloud that exists and has succeeded (random ids above only reach the 404s)."""
    import json

    from fastapi.testclient import TestClient
    from make_corpus import FAST
    from service_testkit import ply_bytes, wait_job

    from synthetic import shapes

    app = create_app(Settings(REDIS_URL=env.redis_url, DATA_DIR=env.data_dir))
    with TestClient(app) as c:
        r = c.post(
            "/v1/clouds",
            files={"file": ("f.ply", ply_bytes(shapes.sphere(900, seed=808)))},
            data={"params": json.dumps(FAST)},
        )
        job, _ = wait_job(c, r.json()["job_id"], env=env, timeout=120)
        assert job["status"] == "succeeded", job
        cloud_id = job["cloud_id"]
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    failures: dict[str, str] = {}
    n_ops = 0
    for result in schema.get_all_operations():
        op = result.ok()
        if op.method.upper() != "GET" or "{cloud_id}" not in op.path:
            continue
        n_ops += 1

        try:
            _fuzz(op, {"cloud_id": cloud_id})
        except Exception as e:
            failures[op.label] = str(e)[:2000]
    assert n_ops >= 4
    assert not failures, "\n\n".join(f"{k}:\n{v}" for k, v in failures.items())
