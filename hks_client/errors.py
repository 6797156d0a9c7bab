"""Typed errors of the hks-service client, built from RFC 9457 problem+json bodies.

::

    HKSClientError                 base of everything the client raises
    ├── TransportError             no HTTP answer (connection refused, DNS, timeout)
    ├── APIError                   the server answered an error (carries ``problem``)
    │   ├── BadRequest             400, 413, 415, 422: the request or the file is wrong
    │   │   ├── PayloadTooLarge    413
    │   │   ├── UnsupportedMediaType  415
    │   │   └── InvalidInput       422 (``errors`` lists the fields)
    │   ├── Unauthorized           401, 403: missing or wrong API key
    │   ├── NotFound               404: unknown cloud or job
    │   │   └── EndpointUnavailable  404 with no route: the server lacks this endpoint
    │   ├── Conflict               409
    │   │   └── NotReady           409 result-not-ready (``job_status``)
    │   ├── RateLimited            429
    │   ├── NotImplementedOnServer 501
    │   └── ServerError            other 5xx (503 included: ``retry_after``)
    ├── JobFailed                  the job ended ``failed`` (``code``, ``detail``)
    ├── JobCanceled                the job ended ``canceled``
    └── WaitTimeout                the job did not end within the wait's timeout

Each class has an ``exit_code``: the CLI exits with it (see ``hks --help``).
"""

from __future__ import annotations

import json
from typing import Any

import httpx

from api_schemas.jobs import Job
from api_schemas.problems import Problem

#: exit codes of the ``hks`` command, by outcome (documented in README and --help)
EXIT_OK = 0
EXIT_ERROR = 1  # unexpected error (a bug; the message says what)
EXIT_USAGE = 2  # bad command line (click's own code)
EXIT_UNREACHABLE = 3  # no answer from the server
EXIT_NOT_FOUND = 4  # unknown cloud/job, or an endpoint this server lacks
EXIT_JOB_FAILED = 5  # the job failed or was canceled
EXIT_TIMEOUT = 6  # --wait/--timeout ran out
EXIT_BAD_INPUT = 7  # the file or the request was refused (400/413/415/422, unreadable file)
EXIT_AUTH = 8  # 401/403
EXIT_NOT_READY = 9  # 409: the result is not ready yet, or a conflict
EXIT_SERVER = 10  # 5xx, 429: try again later


class HKSClientError(Exception):
    exit_code = EXIT_ERROR

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class TransportError(HKSClientError):
    exit_code = EXIT_UNREACHABLE


class APIError(HKSClientError):
    """An error answer; ``problem`` is the parsed body (a synthetic one if it was not JSON)."""

    def __init__(self, problem: Problem, *, response: httpx.Response | None = None) -> None:
        self.problem = problem
        self.status = problem.status
        self.response = response
        detail = problem.detail or problem.title
        super().__init__(f"{problem.status} {problem.title}: {detail}")

    @property
    def type(self) -> str:
        return self.problem.type

    @property
    def detail(self) -> str | None:
        return self.problem.detail

    @property
    def extensions(self) -> dict[str, Any]:
        return dict(self.problem.model_extra or {})


class BadRequest(APIError):
    exit_code = EXIT_BAD_INPUT


class PayloadTooLarge(BadRequest):
    pass


class UnsupportedMediaType(BadRequest):
    pass


class InvalidInput(BadRequest):
    @property
    def errors(self) -> list[dict[str, Any]]:
        errs = self.extensions.get("errors")
        return list(errs) if isinstance(errs, list) else []


class Unauthorized(APIError):
    exit_code = EXIT_AUTH


class NotFound(APIError):
    exit_code = EXIT_NOT_FOUND


class EndpointUnavailable(NotFound):
    """A 404 from routing, not from a lookup: this server does not have the endpoint."""


class Conflict(APIError):
    exit_code = EXIT_NOT_READY


class NotReady(Conflict):
    @property
    def job_status(self) -> str | None:
        v = self.extensions.get("job_status")
        return str(v) if v is not None else None

    @property
    def job_id(self) -> str | None:
        v = self.extensions.get("job_id")
        return str(v) if v is not None else None


class RateLimited(APIError):
    exit_code = EXIT_SERVER


class NotImplementedOnServer(APIError):
    exit_code = EXIT_NOT_FOUND


class ServerError(APIError):
    exit_code = EXIT_SERVER

    @property
    def retry_after(self) -> float | None:
        if self.response is None:
            return None
        raw = self.response.headers.get("retry-after")
        try:
            return float(raw) if raw is not None else None
        except ValueError:
            return None


class JobFailed(HKSClientError):
    exit_code = EXIT_JOB_FAILED

    def __init__(self, job: Job) -> None:
        self.job = job
        self.code = job.error.code if job.error else "unknown"
        self.detail = job.error.detail if job.error else ""
        super().__init__(f"job {job.job_id} failed: {self.code}: {self.detail}".rstrip(": "))


class JobCanceled(HKSClientError):
    exit_code = EXIT_JOB_FAILED

    def __init__(self, job: Job) -> None:
        self.job = job
        super().__init__(f"job {job.job_id} was canceled")


class WaitTimeout(HKSClientError):
    exit_code = EXIT_TIMEOUT

    def __init__(self, job: Job, timeout: float) -> None:
        self.job = job
        self.timeout = timeout
        stage = f", stage {job.stage}" if job.stage else ""
        super().__init__(
            f"job {job.job_id} still {job.status.value}{stage} "
            f"({job.progress:.0%}) after {timeout:g} s"
        )


_BY_STATUS: dict[int, type[APIError]] = {
    400: BadRequest,
    401: Unauthorized,
    403: Unauthorized,
    404: NotFound,
    409: Conflict,
    413: PayloadTooLarge,
    415: UnsupportedMediaType,
    422: InvalidInput,
    429: RateLimited,
    501: NotImplementedOnServer,
}


def problem_of(response: httpx.Response) -> Problem:
    """The response's problem body, or one made from its status if it has none."""
    body: Any = None
    try:
        body = response.json()
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError):
        body = None
    if isinstance(body, dict) and "status" in body and "title" in body:
        try:
            return Problem.model_validate(body)
        except ValueError:
            pass
    phrase = response.reason_phrase or "Error"
    text = response.text.strip().splitlines()[0][:200] if response.text.strip() else None
    if isinstance(body, dict) and isinstance(body.get("detail"), str):
        text = body["detail"]
    return Problem(title=phrase, status=response.status_code, detail=text)


def error_from_response(response: httpx.Response) -> APIError:
    """The typed error for an error answer."""
    p = problem_of(response)
    cls: type[APIError]
    if p.status == 404 and p.type == "about:blank":
        cls = EndpointUnavailable
    elif p.status == 409 and p.type.endswith(":result-not-ready"):
        cls = NotReady
    elif p.status in _BY_STATUS:
        cls = _BY_STATUS[p.status]
    elif 400 <= p.status < 500:
        cls = BadRequest
    else:
        cls = ServerError
    return cls(p, response=response)
