"""The ids in a request's path on every log record of its handling (an ASGI middleware
over :func:`jobs.log_config.log_context`)."""

from __future__ import annotations

import re
from typing import Any

from jobs.log_config import log_context

_IDS_IN_PATH = re.compile(r"\b(cld|job)_[0-9a-z]+")


class LogContextMiddleware:
    """ASGI middleware: the cloud and job ids in a request's path are on every
    record logged while it is handled (each request runs in its own context)."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope.get("type") != "http":
            await self.app(scope, receive, send)
            return
        ids: dict[str, str | None] = {}
        for m in _IDS_IN_PATH.finditer(scope.get("path", "")):
            ids["cloud_id" if m.group(1) == "cld" else "job_id"] = m.group(0)
        with log_context(**ids):
            await self.app(scope, receive, send)
