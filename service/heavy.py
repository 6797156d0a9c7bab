"""Expensive queries run in a pool of their own, bounded, away from the probes.

``GET /v1/embedding``, ``similar?mode=partial``, ``POST /v1/similarity``,
``highlights`` and ``segments`` with a threshold of the request's own can take
from tens of milliseconds to seconds of CPU.  In the request thread pool they
would queue in front of everything else; here they get ``HEAVY_QUERY_WORKERS``
threads (default half the cores, at most 4), running at a lower scheduling
priority than the event loop, and at most ``HEAVY_QUERY_QUEUE`` waiting
requests more.  Past that
the request is refused at once with 503 and ``Retry-After`` (``Busy``): a flood
of them costs the server a counter increment each, not a thread and a queue
slot held for seconds.  The probes (``/healthz``, ``/readyz``) are ``async``
and do no blocking work, so they answer from the event loop whatever these
threads are doing.

``@heavy("what")`` wraps a plain (sync) route function: FastAPI still reads
its signature (``functools.wraps``), and the wrapper runs it in the pool of
the request's ``state`` (``when`` decides per request, e.g. only for
``mode=partial``; otherwise it runs in the ordinary thread pool).

Small caches that go with them: ``LRU`` (per API process, bounded), used for
embeddings (keyed by the library's content, so a label change does not drop
them) and for segmentations computed on request (per cloud and parameters; a
cloud's results never change once it succeeded, and a cloud id is never reused).
"""

from __future__ import annotations

import asyncio
import contextvars
import functools
import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Generic, TypeVar

from fastapi.concurrency import run_in_threadpool

from .errors import Busy

T = TypeVar("T")
V = TypeVar("V")


#: how much lower the heavy threads' scheduling priority is (Linux niceness is per
#: thread): on a busy box the event loop, and so the probes, win the CPU
NICE_INCREMENT = 5


def default_workers() -> int:
    """Half the cores (1 on 2 cores: the other one stays for the event loop), at most 4."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(4, (cores or 2) // 2))


def _lower_priority() -> None:
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + NICE_INCREMENT)
    except (AttributeError, OSError):  # not Linux, or not allowed: keep the priority
        pass


class HeavyPool:
    def __init__(self, workers: int | None, queue: int, retry_after_s: int = 2) -> None:
        self.workers = max(1, workers or default_workers())
        self.capacity = self.workers + max(0, queue)
        self.retry_after_s = retry_after_s
        # made on first use, and again after close(): an app may be served again
        # after its lifespan ended (tests, ASGI tools that skip the lifespan)
        self._pool: ThreadPoolExecutor | None = None
        self._pool_lock = threading.Lock()
        self._admitted = 0  # running + waiting; touched on the event loop only
        self.refused = 0

    async def run(self, what: str, fn: Callable[..., T], /, **kwargs: Any) -> T:
        if self._admitted >= self.capacity:
            self.refused += 1
            raise Busy(
                f"Too many {what} queries are running or waiting; retry in {self.retry_after_s} s.",
                self.retry_after_s,
            )
        self._admitted += 1
        try:
            ctx = contextvars.copy_context()  # the request's log context goes along
            call = functools.partial(ctx.run, fn, **kwargs)
            return await asyncio.get_running_loop().run_in_executor(self._executor(), call)
        finally:
            self._admitted -= 1

    def _executor(self) -> ThreadPoolExecutor:
        with self._pool_lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(
                    self.workers, thread_name_prefix="heavy-query", initializer=_lower_priority
                )
            return self._pool

    def close(self) -> None:
        with self._pool_lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)


def heavy(
    what: str, when: Callable[[dict[str, Any]], bool] | None = None
) -> Callable[[Callable[..., T]], Callable[..., Any]]:
    """Run a sync route function in the request state's ``HeavyPool``."""

    def deco(fn: Callable[..., T]) -> Callable[..., Any]:
        @functools.wraps(fn)
        async def route(**kwargs: Any) -> T:
            if when is not None and not when(kwargs):
                return await run_in_threadpool(fn, **kwargs)
            pool: HeavyPool = kwargs["state"].heavy
            return await pool.run(what, fn, **kwargs)

        return route

    return deco


class LRU(Generic[V]):
    """A small thread-safe least-recently-used map."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._d: OrderedDict[Hashable, V] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def get(self, key: Hashable) -> V | None:
        with self._lock:
            v = self._d.get(key)
            if v is None:
                self.misses += 1
                return None
            self._d.move_to_end(key)
            self.hits += 1
            return v

    def put(self, key: Hashable, value: V) -> None:
        with self._lock:
            self._d[key] = value
            self._d.move_to_end(key)
            while len(self._d) > self.size:
                self._d.popitem(last=False)
