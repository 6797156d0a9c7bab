"""Logging of the API, the workers and ``make run`` (below both: the service and the
worker import it, it imports neither): text for people, or one JSON
object a line (``LOG_FORMAT=json``) for log collectors, with the job and cloud
ids of the work in hand.

Ids come from a context (:func:`set_log_context` / :func:`log_context`; a
work-horse sets them once, since it runs one job) or from a record's
``extra={"job_id": ..., "cloud_id": ...}``.  A JSON line::

    {"ts": "2026-12-13T10:02:03.123Z", "level": "info", "logger": "worker.tasks",
     "msg": "job job_01... failed: too_few_points: ...", "process": 4242,
     "component": "worker", "job_id": "job_01...", "cloud_id": "cld_01..."}
"""

from __future__ import annotations

import contextvars
import json
import logging
import os
import re
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, Literal

ID_FIELDS = ("job_id", "cloud_id")
_context: contextvars.ContextVar[dict[str, str] | None] = contextvars.ContextVar(
    "hks_log_context", default=None
)


def set_log_context(**ids: str | None) -> None:
    """Attach ids (``job_id``, ``cloud_id``) to every record logged from here on."""
    cur = dict(_context.get() or {})
    cur.update({k: v for k, v in ids.items() if v is not None})
    _context.set(cur)


def clear_log_context() -> None:
    _context.set(None)


@contextmanager
def log_context(**ids: str | None) -> Iterator[None]:
    token = _context.set({**(_context.get() or {}), **{k: v for k, v in ids.items() if v}})
    try:
        yield
    finally:
        _context.reset(token)


class ContextFilter(logging.Filter):
    """Copies the context's ids onto each record (``record.job_id`` ...)."""

    def filter(self, record: logging.LogRecord) -> bool:
        for k, v in (_context.get() or {}).items():
            if not getattr(record, k, None):
                setattr(record, k, v)
        return True


class JsonFormatter(logging.Formatter):
    def __init__(self, component: str | None = None) -> None:
        super().__init__()
        self.component = component

    def format(self, record: logging.LogRecord) -> str:
        ts = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
        out: dict[str, Any] = {
            "ts": f"{ts}.{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
            "process": record.process,
        }
        if self.component:
            out["component"] = self.component
        for k in ID_FIELDS:
            v = getattr(record, k, None)
            if v:
                out[k] = v
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029\u202a-\u202e\u2066-\u2069]")


def escape_control(text: str) -> str:
    """``text`` with control characters as escapes (``\\n``, ``\\x1b``, ``\\u202e``)."""
    return _CONTROL.sub(lambda m: m.group(0).encode("unicode_escape").decode("ascii"), text)


class TextFormatter(logging.Formatter):
    """``<time> <component>[pid] LEVEL message [job_id=.. cloud_id=..]``."""

    def __init__(self, component: str | None = None) -> None:
        super().__init__(
            f"%(asctime)s {component or '%(name)s'}[%(process)d] %(levelname)s %(message)s"
        )

    def format(self, record: logging.LogRecord) -> str:
        # one record, one line: control characters of the message (a percent-encoded
        # newline in a path, an escape sequence in a name) are written escaped, so no
        # request can forge a log line or drive the terminal that reads the log
        msg = record.getMessage()
        safe = escape_control(msg)
        if safe != msg:
            record = logging.makeLogRecord({**record.__dict__, "msg": safe, "args": None})
        line = super().format(record)
        ids = " ".join(f"{k}={getattr(record, k)}" for k in ID_FIELDS if getattr(record, k, None))
        return f"{line} [{ids}]" if ids else line


def configure(
    component: str,
    *,
    level: str | int | None = None,
    fmt: Literal["text", "json"] | str | None = None,
) -> None:
    """Root logging for one process: stdout, the chosen format, the id filter.

    ``fmt`` and ``level`` default to the ``LOG_FORMAT`` (text) and ``LOG_LEVEL``
    (info) environment variables.  Uvicorn's loggers are routed through the root.
    """
    fmt = (fmt or os.environ.get("LOG_FORMAT") or "text").lower()
    lvl = level if level is not None else os.environ.get("LOG_LEVEL", "info")
    if isinstance(lvl, str):
        lvl = logging.getLevelName(lvl.upper())
        if not isinstance(lvl, int):
            lvl = logging.INFO
    handler = logging.StreamHandler(sys.stdout)
    handler.setFormatter(JsonFormatter(component) if fmt == "json" else TextFormatter(component))
    handler.addFilter(ContextFilter())
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(lvl)
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access", "rq.worker"):
        lg = logging.getLogger(name)
        for h in list(lg.handlers):
            lg.removeHandler(h)
        lg.propagate = True
