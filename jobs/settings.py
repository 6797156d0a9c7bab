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

    def require_redis_url(self) -> str:
        if not self.REDIS_URL:
            raise RuntimeError(
                "REDIS_URL is not set (python -m service.run starts a private Redis)"
            )
        return self.REDIS_URL
