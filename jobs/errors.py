"""Errors of the job layer (records, store, queue).

::

    JobsError                  base
    ├── NotFound               an id that names nothing (carries kind, id)
    │   ├── CloudNotFound
    │   ├── JobNotFound
    │   └── CloudGone      the cloud was deleted while its job was storing results
    ├── InvalidTransition      a job cannot go to the asked state (carries status)
    ├── ArtifactMissing        a stored array is not there (carries cloud_id, name)
    └── IdempotencyConflict    an Idempotency-Key reused for a different upload

The HTTP edge maps them to status codes in one table (service/errors.py).
"""

from __future__ import annotations


class JobsError(Exception):
    def __init__(self, detail: str) -> None:
        super().__init__(detail)
        self.detail = detail


class NotFound(JobsError):
    kind = "resource"

    def __init__(self, id_: str) -> None:
        super().__init__(f"No {self.kind} with id {id_!r}.")
        self.id = id_


class CloudNotFound(NotFound):
    kind = "cloud"


class JobNotFound(NotFound):
    kind = "job"


class CloudGone(CloudNotFound):
    """The cloud's directory vanished (a DELETE) while a job was storing its results."""


class InvalidTransition(JobsError):
    def __init__(self, detail: str, *, status: str) -> None:
        super().__init__(detail)
        self.status = status


class ArtifactMissing(JobsError):
    def __init__(self, cloud_id: str, name: str) -> None:
        super().__init__(f"Stored result {name!r} of cloud {cloud_id!r} is missing.")
        self.cloud_id = cloud_id
        self.name = name


class IdempotencyConflict(JobsError):
    def __init__(self) -> None:
        super().__init__(
            "This Idempotency-Key was already used for a different upload "
            "(another file, name or parameters)."
        )


def redis_full(exc: BaseException) -> bool:
    """Redis refused a write because it is at ``maxmemory`` (``noeviction``).

    redis-py raises ``OutOfMemoryError`` for a plain command; inside a Lua script
    or a MULTI the same refusal comes back as a ``ResponseError`` (or an
    ``ExecAbortError``) whose text carries it."""
    from redis.exceptions import OutOfMemoryError, ResponseError

    if isinstance(exc, OutOfMemoryError):
        return True
    text = str(exc)
    return isinstance(exc, ResponseError) and (
        "OOM command not allowed" in text or "used memory > 'maxmemory'" in text
    )
