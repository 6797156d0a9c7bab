"""Service settings, from the environment (read once, at the edge, and passed on)."""

from __future__ import annotations

from pydantic import Field

from jobs.settings import CommonSettings


class Settings(CommonSettings):
    HOST: str = Field(default="127.0.0.1", description="Address uvicorn listens on.")
    PORT: int = Field(default=8000, ge=1, le=65535)
    MAX_UPLOAD_BYTES: int = Field(
        default=512 * 2**20, ge=1024, description="Largest upload (413 above)."
    )
    MAX_POINTS: int = Field(default=2_000_000, ge=30, description="Cap on points kept per cloud.")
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
