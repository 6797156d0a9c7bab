"""What request handlers share, built once by ``create_app`` and found on ``app.state``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, Request
from redis import Redis

from jobs.queue import JobQueue
from jobs.records import Records
from jobs.store import ArtifactStore

from .admission import Admission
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
    #: this process's copy of the similarity library (analysis queries)
    library: LibraryCache = field(default_factory=LibraryCache)


def get_state(request: Request) -> AppState:
    state: AppState = request.app.state.hks
    return state


State = Annotated[AppState, Depends(get_state)]
