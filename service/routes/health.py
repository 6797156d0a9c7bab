"""Liveness, readiness and metrics."""

from __future__ import annotations

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from api_schemas.health import Health, Readiness
from jobs import keys

from ..errors import problem, responses
from ..state import State

router = APIRouter(tags=["operations"])


@router.get("/healthz", response_model=Health)
async def healthz() -> Health:
    """The process is up (it checks nothing else, so that a Redis outage does not
    get a healthy service restarted).  ``async`` and the probes do no blocking
    work: they answer from the event loop however busy the thread pools are."""
    return Health()


@router.get("/readyz", response_model=Readiness, responses=responses(503))
async def readyz(state: State) -> Readiness | JSONResponse:
    """Redis answers and accepts writes, and the artifact store is writable."""
    checks: dict[str, str] = {}
    try:
        await state.probe_redis.set(keys.READY_PROBE, "1", ex=10)
        checks["redis"] = "ok"
    except Exception as e:
        checks["redis"] = f"error: {e}"
    try:
        state.store.check_writable()
        checks["store"] = "ok"
    except Exception as e:
        checks["store"] = f"error: {e}"
    if all(v == "ok" for v in checks.values()):
        return Readiness(status="ok", checks=checks)
    return problem(
        503,
        "Not ready: " + ", ".join(f"{k} {v}" for k, v in checks.items() if v != "ok"),
        slug="not-ready",
        checks=checks,
    )


@router.get("/metrics", response_class=Response)
def metrics(state: State) -> Response:
    """Prometheus text format."""
    return Response(generate_latest(state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
