"""What request handlers share, built once by ``create_app`` and found on ``app.state``."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Annotated

from fastapi import Depends, Request
from redis import Redis
from redis.asyncio import Redis as AsyncRedis

from jobs.queue import JobQueue
from jobs.records import Records
from jobs.store import ArtifactStore

from .admission import Admission
from .auth import Caller, caller_of
from .errors import Forbidden
from .heavy import HeavyPool
from .library_cache import LibraryCache
from .metrics import Metrics
from .settings import Settings


@dataclass
class AppState:
    settings: Settings
    redis: Redis
    records: Records
    store: ArtifactStore
    queue: JobQueue
    metrics: Metrics
    admission: Admission
    heavy: HeavyPool
    probe_redis: AsyncRedis
    #: this process's copy of the similarity library (analysis queries)
    library: LibraryCache = field(default_factory=LibraryCache)
    #: who sent the request (``get_state`` sets it; None only outside a request,
    #: where nothing is scoped)
    caller: Caller | None = None


#: what a reader may send besides GET/HEAD: queries that write nothing
READ_ONLY_POSTS = frozenset({"/v1/similarity"})


async def get_state(request: Request) -> AppState:
    """The shared state, with the request's caller; 403 for a reader's writes.

    ``async`` (it does no I/O): resolved on the event loop, so even the probes'
    dependency never waits for a thread."""
    shared: AppState = request.app.state.hks
    caller = caller_of(request.scope)
    if (
        request.method not in ("GET", "HEAD", "OPTIONS")
        and request.url.path not in READ_ONLY_POSTS
        and not caller.may_write()
    ):
        raise Forbidden(
            f"The key {caller.client!r} has the role {caller.role or 'none'}: it may read, "
            "not upload, change or delete."
        )
    return replace(shared, caller=caller)


State = Annotated[AppState, Depends(get_state)]
