"""``create_app(settings)``: the FastAPI application, everything passed explicitly."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from redis import Redis
from redis.asyncio import Redis as AsyncRedis

from jobs import keys, telemetry
from jobs.queue import JobQueue, QueuePolicy
from jobs.records import Records
from jobs.retention import Policies
from jobs.store import DirectoryStore

from . import docs, errors
from .admission import Admission, BodyTimeoutMiddleware, capped_sniffer, sweep_stale_uploads
from .auth import APIKeyMiddleware, load_source
from .heavy import HeavyPool
from .limits import RequestLimitsMiddleware
from .log_context import LogContextMiddleware
from .metrics import Metrics, MetricsMiddleware
from .routes import ROUTERS
from .settings import Settings
from .state import AppState
from .upload import Sniffer

log = logging.getLogger(__name__)


def create_app(settings: Settings, *, sniff: Sniffer | None = None) -> FastAPI:
    """Build the app.  ``sniff`` decides upload formats (default: the core's sniffer)."""
    if sniff is None:
        from .formats import sniff as core_sniff

        sniff = core_sniff
    # before anything else: no Redis connection for a server that may not start
    keyring = load_source(
        settings.API_KEYS, settings.API_KEYS_FILE, require=settings.REQUIRE_API_KEYS
    )
    policies = Policies.from_settings(settings)  # a bad TENANT_POLICY stops the start
    # RQ needs undecoded responses; records decode what they read
    redis = Redis.from_url(
        settings.require_redis_url(),
        socket_timeout=10,
        socket_connect_timeout=5,
        health_check_interval=30,
    )
    records = Records(redis)
    # the probes' own client: /readyz answers from the event loop, never from a
    # thread pool that expensive queries could fill (service/heavy.py)
    probe_redis = AsyncRedis.from_url(
        settings.require_redis_url(), socket_timeout=2, socket_connect_timeout=2
    )
    metrics = Metrics()
    queue = JobQueue(
        redis, records, QueuePolicy(timeout_s=settings.JOB_TIMEOUT_S, retries=settings.JOB_RETRIES)
    )
    metrics.watch_queue(queue.depth)
    metrics.watch_jobs(lambda: telemetry.read(redis))
    state = AppState(
        settings=settings,
        redis=redis,
        records=records,
        store=DirectoryStore(settings.DATA_DIR),
        queue=queue,
        metrics=metrics,
        admission=Admission(
            redis,
            keys.QUEUE,
            max_active=settings.MAX_ACTIVE_JOBS,
            max_active_per_client=settings.MAX_ACTIVE_JOBS_PER_CLIENT,
            retry_after_s=settings.RETRY_AFTER_S,
            dedup=settings.DEDUP_UPLOADS,
            dedup_ttl_s=settings.IDEMPOTENCY_TTL_S,
            policies=policies,
            redis_admit_fraction=settings.REDIS_ADMIT_FRACTION,
            max_uploads=settings.MAX_UPLOADS_IN_FLIGHT,
            max_uploads_per_client=settings.MAX_UPLOADS_IN_FLIGHT_PER_CLIENT,
            reservation_ttl_s=settings.UPLOAD_TIMEOUT_S + 60,
        ),
        heavy=HeavyPool(settings.HEAVY_QUERY_WORKERS, settings.HEAVY_QUERY_QUEUE),
        probe_redis=probe_redis,
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # part files of uploads cut short by a killed API process
        sweep_stale_uploads(settings.DATA_DIR / "uploads", settings.BODY_IDLE_TIMEOUT_S)
        try:  # records of before tenants join the default tenant (once)
            if n := records.migrate_tenants():
                log.info("gave %d cloud(s) of before tenants the tenant 'default'", n)
        except Exception as e:  # Redis not up yet: the next start does it
            log.warning("tenant migration not done: %s", e)
        yield
        state.heavy.close()
        await probe_redis.aclose()
        redis.close()

    app = FastAPI(
        title="hks-service",
        summary="Heat Kernel Signatures of point clouds of engineering parts.",
        version="1",
        lifespan=lifespan,
        docs_url=None,  # docs.install serves them from local assets
        redoc_url=None,
    )
    app.state.hks = state
    app.state.sniff = capped_sniffer(sniff, settings.MAX_POINTS)
    errors.install(app)
    docs.install(app)
    for r in ROUTERS:
        app.include_router(r)
    app.add_middleware(
        RequestLimitsMiddleware,
        max_url=settings.MAX_URL_BYTES,
        max_body=settings.MAX_JSON_BODY_BYTES,
        max_depth=settings.MAX_JSON_DEPTH,
    )
    app.add_middleware(
        BodyTimeoutMiddleware,
        idle_s=settings.BODY_IDLE_TIMEOUT_S,
        total_s=settings.UPLOAD_TIMEOUT_S,
    )
    app.add_middleware(APIKeyMiddleware, ring=keyring)
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    app.add_middleware(LogContextMiddleware)  # ids of the path on the request's logs
    return app


def app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory service.app:app_from_env`` (settings from the env)."""
    from jobs.log_config import configure

    settings = Settings()
    configure("api", level=settings.LOG_LEVEL)  # LOG_FORMAT=json: JSON lines, uvicorn's too
    return create_app(settings)
