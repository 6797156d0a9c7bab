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


CHECKS = [
    checks.not_a_server_error,
    checks.status_code_conformance,
    checks.content_type_conformance,
    checks.response_schema_conformance,
]


def test_no_5xx_and_responses_conform() -> None:
    schema = schemathesis.openapi.from_asgi("/openapi.json", _app())
    failures: dict[str, str] = {}
    n_ops = 0
    for result in schema.get_all_operations():
        op = result.ok()
        n_ops += 1

        @given(case=op.as_strategy())
        @settings(
            max_examples=EXAMPLES,
            deadline=None,
            suppress_health_check=list(HealthCheck),
            derandomize=True,
            database=None,
        )
        def run(case: Any) -> None:
            case.call_and_validate(checks=CHECKS)

        try:
            run()
        except Exception as e:  # one operation's failure must not hide the others'
            failures[op.label] = str(e)[:2000]
    assert n_ops >= 8
    assert not failures, "\n\n".join(f"{k}:\n{v}" for k, v in failures.items())
