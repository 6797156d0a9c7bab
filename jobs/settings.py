"""Settings the service and the worker share.  Read from the environment at the edges only."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class CommonSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="", case_sensitive=True, extra="ignore")

    REDIS_URL: str | None = Field(
        default=None,
        description="Redis to use; unset, `make run` starts a private one under DATA_DIR.",
    )
    DATA_DIR: Path = Field(
        default=Path("./var"), description="Artifact store and private Redis data."
    )
    # -- storage bounds per tenant (jobs/retention.py): quotas refused by the API,
    # retention applied by the workers' maintenance pass; TENANT_POLICY overrides
    # them per tenant: "factory-a:keep_days=30,max_clouds=500;factory-b:max_bytes=5e9"
    RETENTION_DAYS: float = Field(
        default=0, ge=0, description="Delete clouds older than this (0: keep; pinned: kept)."
    )
    RETENTION_MAX_CLOUDS: int = Field(
        default=0, ge=0, description="Keep a tenant's newest N clouds (0: all; pinned: kept)."
    )
    TENANT_MAX_CLOUDS: int = Field(
        default=0, ge=0, description="Clouds a tenant may store (507 above; 0: no quota)."
    )
    TENANT_MAX_BYTES: int = Field(
        default=0, ge=0, description="Bytes (uploads + results) a tenant may store (507; 0: none)."
    )
    TENANT_POLICY: str | None = Field(
        default=None, description="Per-tenant overrides of the four settings above."
    )

    def require_redis_url(self) -> str:
        if not self.REDIS_URL:
            raise RuntimeError(
                "REDIS_URL is not set (python -m service.run starts a private Redis)"
            )
        return self.REDIS_URL
