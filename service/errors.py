"""Errors of the HTTP layer and the one table that maps every layer's errors to HTTP.

::

    ServiceError                  base of what the HTTP layer raises itself
    ├── PayloadTooLarge           the upload is over MAX_UPLOAD_BYTES (carries limit)
    ├── UnsupportedMediaType      not multipart, or a file format we do not read
    ├── InvalidInput              a request that cannot mean anything (carries errors)
    ├── ResultNotReady            the cloud's job has not succeeded (carries job status)
    ├── JobAlreadyEnded           cancel of a job that ended (carries job status)
    ├── TooManyJobs               admission: too many active jobs (429, Retry-After)
    ├── TooManyUploads            admission: too many upload bodies in flight (429)
    ├── UriTooLong                path + query over MAX_URL_BYTES (414)
    ├── Busy                      a bounded resource (renders at once, the heavy-query
    │                             pool) is taken (503, Retry-After)
    ├── RequestTimedOut           a request body that stalled or dragged on (408)
    ├── IdempotencyInProgress     the first request with the key has not finished (409)
    ├── Forbidden                 the key's role may not do this (403; never about existence)
    ├── QuotaExceeded             the tenant's storage quota is full (507)
    ├── StoreFull                 Redis is (nearly) at maxmemory (503, Retry-After)
    └── NotImplementedYet         a feature of the contract this server does not have yet

Deeper layers raise their own errors (``jobs.errors``) and never ``HTTPException``;
``PROBLEMS`` below decides the status of each, and the handlers answer
``application/problem+json`` (RFC 9457) for them, for request validation, for
routing's 404/405, for an unreachable or full Redis (503, Retry-After) and for
anything unexpected (500).
"""

from __future__ import annotations

import logging
import re
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import ResponseError as RedisResponseError
from redis.exceptions import TimeoutError as RedisTimeoutError
from starlette.exceptions import HTTPException as StarletteHTTPException

from api_schemas.problems import PROBLEM_MEDIA_TYPE, Problem
from jobs import errors as jobs_errors
from jobs.errors import redis_full

log = logging.getLogger(__name__)


class ServiceError(Exception):
    def __init__(self, detail: str, **extensions: Any) -> None:
        super().__init__(detail)
        self.detail = detail
        self.extensions = extensions


class PayloadTooLarge(ServiceError):
    def __init__(self, limit: int) -> None:
        super().__init__(f"The upload exceeds the limit of {limit} bytes.", limit_bytes=limit)


class UnsupportedMediaType(ServiceError):
    pass


class InvalidInput(ServiceError):
    """Always carries ``errors`` (``loc``, ``msg``, ``type``), as request validation does:
    the one given, or one made of the detail and ``loc`` (e.g. ``["query", "scale"]``)."""

    def __init__(
        self, detail: str, *, loc: list[str | int] | None = None, **extensions: Any
    ) -> None:
        if "errors" not in extensions:
            extensions["errors"] = [{"loc": list(loc or []), "msg": detail, "type": "value_error"}]
        super().__init__(detail, **extensions)


class ResultNotReady(ServiceError):
    def __init__(self, cloud_id: str, job_id: str, status: str) -> None:
        super().__init__(
            f"The analysis of cloud {cloud_id!r} has not succeeded (its job is {status}).",
            job_id=job_id,
            job_status=status,
        )


class JobAlreadyEnded(ServiceError):
    def __init__(self, job_id: str, status: str) -> None:
        super().__init__(f"Job {job_id!r} has already ended ({status}).", job_status=status)


class NotImplementedYet(ServiceError):
    pass


class ResultUnavailable(ServiceError):
    """The cloud's analysis succeeded but lacks this result (e.g. too few eigenpairs
    for a global descriptor, or analysed before the result existed)."""


class TooManyJobs(ServiceError):
    def __init__(self, scope: str, active: int, limit: int, retry_after_s: int) -> None:
        who = "this client has" if scope == "client" else "the service has"
        super().__init__(
            f"Too many analyses in progress: {who} {active} queued or running "
            f"(limit {limit}). Retry later.",
            limit_scope=scope,
            active_jobs=active,
            limit=limit,
        )
        self.headers = {"Retry-After": str(retry_after_s)}


class TooManyUploads(ServiceError):
    def __init__(self, scope: str, in_flight: int, limit: int, retry_after_s: int) -> None:
        who = "this client has" if scope == "client" else "the service has"
        super().__init__(
            f"Too many uploads in progress: {who} {in_flight} being received "
            f"(limit {limit}). Retry later.",
            limit_scope=scope,
            uploads_in_flight=in_flight,
            limit=limit,
        )
        self.headers = {"Retry-After": str(retry_after_s)}


class UriTooLong(ServiceError):
    def __init__(self, length: int, limit: int) -> None:
        super().__init__(
            f"The request's path and query are {length} bytes; at most {limit} are accepted.",
            length=length,
            limit_bytes=limit,
        )


class Busy(ServiceError):
    def __init__(self, detail: str, retry_after_s: int) -> None:
        super().__init__(detail)
        self.headers = {"Retry-After": str(retry_after_s)}


class RequestTimedOut(ServiceError):
    pass


class IdempotencyInProgress(ServiceError):
    def __init__(self) -> None:
        super().__init__(
            "The first request with this Idempotency-Key is still being processed; retry."
        )
        self.headers = {"Retry-After": "1"}


class Forbidden(ServiceError):
    pass


class QuotaExceeded(ServiceError):
    """A tenant at its storage quota (bytes or clouds): 507 Insufficient Storage."""

    def __init__(self, tenant: str, what: str, used: int, limit: int, adding: int) -> None:
        unit = " bytes" if what == "bytes" else " clouds"
        super().__init__(
            f"The storage quota of tenant {tenant!r} is full: {used}{unit} stored, "
            f"limit {limit}{unit}, this upload needs {adding} more. Delete clouds "
            "(or ask the operator for a larger quota) and retry.",
            quota=what,
            used=used,
            limit=limit,
        )


#: Retry-After of a 503 for a full Redis: the workers free memory as jobs end,
#: retention and the sweeper within a maintenance pass
REDIS_FULL_RETRY_S = 30


class StoreFull(ServiceError):
    def __init__(self, nearly: bool = True) -> None:
        super().__init__(
            "The job store (Redis) is "
            + (
                "nearly full: uploads are refused until jobs end or retention frees memory"
                if nearly
                else "full: nothing was accepted"
            )
            + "; try again later."
        )
        self.headers = {"Retry-After": str(REDIS_FULL_RETRY_S)}


#: error class -> (HTTP status, problem type slug); looked up along the MRO
PROBLEMS: dict[type[Exception], tuple[int, str]] = {
    PayloadTooLarge: (413, "payload-too-large"),
    UnsupportedMediaType: (415, "unsupported-media-type"),
    InvalidInput: (422, "invalid-input"),
    ResultNotReady: (409, "result-not-ready"),
    JobAlreadyEnded: (409, "job-already-ended"),
    NotImplementedYet: (501, "not-implemented"),
    ResultUnavailable: (409, "result-unavailable"),
    TooManyJobs: (429, "too-many-jobs"),
    TooManyUploads: (429, "too-many-uploads"),
    UriTooLong: (414, "uri-too-long"),
    Busy: (503, "busy"),
    RequestTimedOut: (408, "request-timeout"),
    IdempotencyInProgress: (409, "idempotency-key-in-progress"),
    Forbidden: (403, "forbidden"),
    QuotaExceeded: (507, "storage-quota-exceeded"),
    StoreFull: (503, "store-full"),
    jobs_errors.NotFound: (404, "not-found"),
    jobs_errors.InvalidTransition: (409, "invalid-transition"),
    # a result file vanished under a succeeded job: ours to fix, not the client's
    jobs_errors.ArtifactMissing: (500, "artifact-missing"),
    # https://datatracker.ietf.org/doc/draft-ietf-httpapi-idempotency-key-header/
    jobs_errors.IdempotencyConflict: (422, "idempotency-key-reused"),
}

TYPE_PREFIX = "urn:hks:problem:"


def problem(
    status: int,
    detail: str | None,
    *,
    slug: str | None = None,
    headers: dict[str, str] | None = None,
    **extensions: Any,
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": TYPE_PREFIX + slug if slug else "about:blank",
        "title": HTTPStatus(status).phrase,
        "status": status,
        "detail": detail,
        **extensions,
    }
    return JSONResponse(body, status_code=status, media_type=PROBLEM_MEDIA_TYPE, headers=headers)


def _lookup(exc: Exception) -> tuple[int, str] | None:
    for cls in type(exc).__mro__:
        if cls in PROBLEMS:
            return PROBLEMS[cls]
    return None


def problem_response(exc: Exception) -> JSONResponse:
    """The problem+json answer of an error of the table (for middleware, outside routing)."""
    found = _lookup(exc)
    assert found is not None, f"{type(exc).__name__} is not in PROBLEMS"
    status, slug = found
    ext = exc.extensions if isinstance(exc, ServiceError) else {}
    headers = getattr(exc, "headers", None)
    return problem(status, getattr(exc, "detail", str(exc)), slug=slug, headers=headers, **ext)


async def _layer_error(request: Request, exc: Exception) -> JSONResponse:
    found = _lookup(exc)
    assert found is not None
    if found[0] >= 500:
        log.error("%s on %s %s: %s", type(exc).__name__, request.method, request.url.path, exc)
    return problem_response(exc)


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = [
        {"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
        for e in exc.errors()
    ]
    first = errors[0] if errors else None
    detail = (
        f"{'.'.join(map(str, first['loc']))}: {first['msg']}"
        if first
        else "The request is invalid."
    )
    return problem(422, detail, slug="invalid-input", errors=errors)


#: FastAPI's detail when a body it should parse as JSON cannot be read (e.g. not UTF-8)
_BODY_PARSE_ERROR = "There was an error parsing the body"


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    detail = exc.detail if isinstance(exc.detail, str) else None
    headers = dict(exc.headers or {})
    if exc.status_code == 400 and detail == _BODY_PARSE_ERROR:
        # the framework's bare 400: the same invalid-input problem as a JSON syntax error
        msg = "The body is not JSON (it could not be decoded as UTF-8 JSON)."
        errors = [{"loc": ["body"], "msg": msg, "type": "json_invalid"}]
        return problem(422, f"body: {msg}", slug="invalid-input", errors=errors)
    if exc.status_code == 404 and detail == "Not Found":
        detail = f"No route {request.url.path!r}."
    elif exc.status_code == 405:
        detail = f"Method {request.method} is not allowed on {request.url.path!r}."
        allowed = allowed_methods(request)
        if allowed:
            headers["Allow"] = ", ".join(allowed)
    return problem(exc.status_code, detail, headers=headers)


def allowed_methods(request: Request) -> list[str]:
    """Every method the API documents on this path.  Starlette's 405 names only the
    first route's, and a resource here has one route per method (often in several
    routers), so the paths of the OpenAPI schema decide."""
    table = getattr(request.app.state, "allowed_methods", None)
    if table is None:
        table = []
        for template, ops in request.app.openapi().get("paths", {}).items():
            regex = re.compile("^" + re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(template)) + "$")
            table.append((regex, sorted(m.upper() for m in ops if m in _HTTP_METHODS)))
        request.app.state.allowed_methods = table
    path = request.url.path
    return sorted({m for regex, methods in table if regex.match(path) for m in methods})


_HTTP_METHODS = frozenset({"get", "put", "post", "delete", "options", "head", "patch", "trace"})


async def _redis_down(request: Request, exc: Exception) -> JSONResponse:
    log.error("redis unavailable on %s %s: %s", request.method, request.url.path, exc)
    return problem(
        503,
        "The job store (Redis) is unavailable; try again shortly.",
        slug="unavailable",
        headers={"Retry-After": "5"},
    )


async def _redis_error(request: Request, exc: Exception) -> JSONResponse:
    if redis_full(exc):
        log.error("redis is full on %s %s: %s", request.method, request.url.path, exc)
        return await _layer_error(request, StoreFull(nearly=False))
    return await _unexpected(request, exc)


async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path)
    return problem(500, "An unexpected error occurred.", slug="internal")


def install(app: FastAPI) -> None:
    for cls in PROBLEMS:
        app.add_exception_handler(cls, _layer_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RedisConnectionError, _redis_down)
    app.add_exception_handler(RedisTimeoutError, _redis_down)
    app.add_exception_handler(RedisResponseError, _redis_error)
    app.add_exception_handler(Exception, _unexpected)


#: for route declarations: documents problem responses in the OpenAPI schema
def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    ref = {"schema": {"$ref": "#/components/schemas/Problem"}}
    return {
        c: {
            "model": Problem,
            "description": HTTPStatus(c).phrase,
            "content": {PROBLEM_MEDIA_TYPE: ref},
        }
        for c in codes
    }
