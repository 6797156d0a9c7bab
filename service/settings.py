"""Service settings, from the environment (read once, at the edge, and passed on)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from jobs.settings import CommonSettings


class Settings(CommonSettings):
    HOST: str = Field(default="127.0.0.1", description="Address uvicorn listens on.")
    PORT: int = Field(default=8000, ge=1, le=65535)
    MAX_UPLOAD_BYTES: int = Field(
        default=512 * 2**20, ge=1024, description="Largest upload (413 above)."
    )
    MAX_POINTS: int = Field(default=2_000_000, ge=30, description="Cap on points kept per cloud.")
    # -- bounds of one request (issue 13; see service/limits.py)
    MAX_JSON_BODY_BYTES: int = Field(
        default=64 * 1024, ge=1024, description="Largest JSON request body (413 above)."
    )
    MAX_JSON_DEPTH: int = Field(
        default=32, ge=2, le=1000, description="Deepest nesting of a JSON body or field (422)."
    )
    MAX_URL_BYTES: int = Field(
        default=8 * 1024, ge=256, description="Longest path + query string (414 above)."
    )
    MAX_SIGNATURE_COLUMNS: int = Field(
        default=256, ge=1, description="Most scales one signature request selects (422 above)."
    )
    RENDER_MAX_SPLATS: int = Field(
        default=8_000_000,
        ge=10_000,
        description="Work of one render.png (points x point_size^2); above: every k-th point.",
    )
    RENDER_CONCURRENCY: int = Field(
        default=2, ge=1, description="render.png pictures drawn at once per API process."
    )
    MAX_UPLOADS_IN_FLIGHT: int = Field(
        default=64, ge=0, description="Upload bodies received at once, in all (429; 0: none)."
    )
    MAX_UPLOADS_IN_FLIGHT_PER_CLIENT: int = Field(
        default=8, ge=0, description="Upload bodies received at once per client (429; 0: none)."
    )
    JOB_TIMEOUT_S: int = Field(default=3600, ge=10, description="Hard time limit of one analysis.")
    JOB_RETRIES: int = Field(
        default=2,
        ge=0,
        le=10,
        description="Retries of a job whose process died (not of bad input).",
    )
    WORKERS: int = Field(
        default=1, ge=0, le=256, description="Workers `make run` starts (0: none)."
    )
    IDEMPOTENCY_TTL_S: int = Field(
        default=24 * 3600, ge=60, description="How long an Idempotency-Key is remembered."
    )
    REDIS_PORT: int | None = Field(
        default=None, description="Port of the private Redis (default: free)."
    )
    REDIS_MAXMEMORY: str = Field(default="1gb", description="maxmemory of the private Redis.")
    SHUTDOWN_GRACE_S: float = Field(
        default=10.0, ge=0, description="Time running jobs get to finish on stop."
    )
    LOG_LEVEL: str = Field(default="info")
    # -- authentication and admission (issue 6; see service/auth.py, service/admission.py)
    API_KEYS: str | None = Field(
        default=None,
        repr=False,
        description="Accepted station keys: name:sha256hex pairs, comma or newline separated.",
    )
    API_KEYS_FILE: Path | None = Field(
        default=None, description="File of name:sha256hex lines (besides API_KEYS)."
    )
    REQUIRE_API_KEYS: bool = Field(
        default=False, description="Refuse to start without API keys (set in docker-compose)."
    )
    MAX_ACTIVE_JOBS: int = Field(
        default=1000, ge=0, description="Queued + running jobs in all (429 above; 0: no bound)."
    )
    MAX_ACTIVE_JOBS_PER_CLIENT: int = Field(
        default=100, ge=0, description="Queued + running jobs per client (429 above; 0: none)."
    )
    RETRY_AFTER_S: int = Field(default=30, ge=1, description="Retry-After of a 429.")
    DEDUP_UPLOADS: bool = Field(
        default=True, description="Same file + same params from a client: the existing job."
    )
    BODY_IDLE_TIMEOUT_S: float = Field(
        default=30.0, gt=0, description="A request body silent this long is cut off (408)."
    )
    UPLOAD_TIMEOUT_S: float = Field(
        default=900.0, gt=0, description="Longest time a request body may take (408)."
    )
    # -- expensive queries (service/heavy.py) and Redis headroom (service/admission.py)
    HEAVY_QUERY_WORKERS: int | None = Field(
        default=None,
        ge=1,
        le=64,
        description="Threads for embedding/partial/similarity queries (default: cores // 2, <= 4).",
    )
    HEAVY_QUERY_QUEUE: int = Field(
        default=16, ge=0, description="Heavy queries that may wait for a thread (503 above)."
    )
    REDIS_ADMIT_FRACTION: float = Field(
        default=0.9,
        gt=0,
        le=1,
        description="Uploads get 503 above this fraction of Redis' maxmemory (1: no check).",
    )
