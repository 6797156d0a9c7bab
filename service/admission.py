"""Admission: what the service refuses before it does any work for a request.

* **Active jobs** (queued + running): at most ``MAX_ACTIVE_JOBS`` in all and
  ``MAX_ACTIVE_JOBS_PER_CLIENT`` per client (API key name, or remote address
  on an open API); over either, ``POST /v1/clouds`` answers 429 with
  ``Retry-After`` *before reading the body*.  The global count is RQ's queue,
  the jobs its workers took but have not started yet, and its started
  registry (O(1) reads); the per-client count is a set of
  job ids per client, pruned of ended jobs in the same Lua call that counts
  it.
* **Uploads in flight**: before a byte of the body is read, one Lua call
  takes a *reservation* (a token in a per-client and a global sorted set,
  scored by its expiry) if the client has fewer than
  ``MAX_UPLOADS_IN_FLIGHT_PER_CLIENT`` bodies in flight, the service fewer
  than ``MAX_UPLOADS_IN_FLIGHT``, and active jobs *plus* reservations stay
  within both job bounds; so N parallel uploads cannot all pass a bound that
  only the first of them has counted.  On submit the reservation becomes the
  job's slot (one MULTI: the job id joins the client's set, the token leaves);
  every other exit (refusal, duplicate, error, client disconnect) releases it,
  and a reservation of a killed API process expires after
  ``UPLOAD_TIMEOUT_S`` + 60 s.
* **Declared size**: a PLY or PCD header names its point count in the first
  bytes; above ``MAX_POINTS`` the upload is refused with 422 while streaming
  (the worker checks again, against the file size too, when it parses).
* **Deduplication**: the same file with the same parameters from the same
  client answers the existing cloud and job (if that job has not failed or
  been canceled) instead of queueing the work again.
* **Slow bodies**: a request body that stalls for ``BODY_IDLE_TIMEOUT_S`` or
  takes longer than ``UPLOAD_TIMEOUT_S`` in all is cut off with 408.
* **Storage quotas** (per tenant, ``TENANT_MAX_CLOUDS`` / ``TENANT_MAX_BYTES``,
  0 for none): a tenant at its quota gets 507 before the body is read (its
  declared length counts), and again once the file's real size is known.
* **Redis headroom**: above ``REDIS_ADMIT_FRACTION`` of Redis' ``maxmemory``,
  uploads get 503 + ``Retry-After`` before anything is written, so that the
  jobs already accepted keep the memory their remaining transitions need
  (noeviction: a full Redis refuses writes).
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import re
import secrets
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from redis import Redis
from rq.registry import StartedJobRegistry
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from hks.io.mesh import looks_like_ascii_stl
from jobs import keys
from jobs.retention import Policies, TenantPolicy

from .errors import (
    InvalidInput,
    QuotaExceeded,
    RequestTimedOut,
    StoreFull,
    TooManyJobs,
    TooManyUploads,
)

log = logging.getLogger(__name__)

PREFIX = f"{keys.PREFIX}:adm"


def client_jobs_key(client: str) -> str:
    """Set: ids of the jobs a client submitted that may still be active."""
    return f"{PREFIX}:client:{hashlib.sha256(client.encode()).hexdigest()[:32]}"


def dedup_key(client: str, sha256: str, params: dict[str, Any]) -> str:
    """String: cloud id of the first upload of this file with these params by this client."""
    h = hashlib.sha256(json.dumps([client, sha256, params], sort_keys=True).encode()).hexdigest()
    return f"{PREFIX}:dedup:{h}"


def client_inflight_key(client: str) -> str:
    """Sorted set: reservation tokens of the client's uploads in flight, by expiry."""
    return f"{PREFIX}:inflight:{hashlib.sha256(client.encode()).hexdigest()[:32]}"


INFLIGHT_KEY = f"{PREFIX}:inflight"

# KEYS: client job set, client reservations, all reservations, RQ queue list, RQ
# started registry, RQ's list of jobs taken by a worker but not yet started.
# ARGV: job hash prefix, now, expiry, token, then the bounds
# (0: none): jobs per client, jobs in all, uploads per client, uploads in all.
# Returns {0} when reserved, else {reason, count}: 1/2 uploads (client/all),
# 3/4 jobs (client/all).
_RESERVE = """
local now = tonumber(ARGV[2])
redis.call('ZREMRANGEBYSCORE', KEYS[2], '-inf', now)
redis.call('ZREMRANGEBYSCORE', KEYS[3], '-inf', now)
local ci = redis.call('ZCARD', KEYS[2])
local gi = redis.call('ZCARD', KEYS[3])
local per_client, all, up_client, up_all =
  tonumber(ARGV[5]), tonumber(ARGV[6]), tonumber(ARGV[7]), tonumber(ARGV[8])
if up_client > 0 and ci >= up_client then return {1, ci} end
if up_all > 0 and gi >= up_all then return {2, gi} end
if per_client > 0 then
  local n = 0
  for _, id in ipairs(redis.call('SMEMBERS', KEYS[1])) do
    local s = redis.call('HGET', ARGV[1] .. id, 'status')
    if s == 'queued' or s == 'running' then n = n + 1
    else redis.call('SREM', KEYS[1], id) end
  end
  if n + ci >= per_client then return {3, n + ci} end
end
if all > 0 then
  -- a job moving from KEYS[6] to KEYS[5] may count twice for an instant: never zero times
  local n = redis.call('LLEN', KEYS[4]) + redis.call('LLEN', KEYS[6])
    + redis.call('ZCARD', KEYS[5]) + gi
  if n >= all then return {4, n} end
end
redis.call('ZADD', KEYS[2], ARGV[3], ARGV[4])
redis.call('ZADD', KEYS[3], ARGV[3], ARGV[4])
redis.call('PEXPIRE', KEYS[2], math.ceil((tonumber(ARGV[3]) - now) * 1000))
return {0}
"""

# KEYS[1] the client's job set; ARGV[1] the job hash prefix. Drops ended or
# deleted jobs and returns how many remain.
_COUNT_ACTIVE = """
local n = 0
for _, id in ipairs(redis.call('SMEMBERS', KEYS[1])) do
  local s = redis.call('HGET', ARGV[1] .. id, 'status')
  if s == 'queued' or s == 'running' then n = n + 1
  else redis.call('SREM', KEYS[1], id) end
end
return n
"""


class Admission:
    def __init__(
        self,
        redis: Redis,
        queue_name: str,
        *,
        max_active: int,
        max_active_per_client: int,
        retry_after_s: int,
        dedup: bool,
        dedup_ttl_s: int,
        policies: Policies | None = None,
        redis_admit_fraction: float = 0.9,
        max_uploads: int = 0,
        max_uploads_per_client: int = 0,
        reservation_ttl_s: float = 960.0,
    ) -> None:
        self.redis = redis
        self.max_uploads = max_uploads
        self.max_uploads_per_client = max_uploads_per_client
        self.reservation_ttl_s = reservation_ttl_s
        self.max_active = max_active
        self.max_per_client = max_active_per_client
        self.retry_after_s = retry_after_s
        self.dedup = dedup
        self.dedup_ttl_s = dedup_ttl_s
        self._count = redis.register_script(_COUNT_ACTIVE)
        self._reserve = redis.register_script(_RESERVE)
        self._queue_key = f"rq:queue:{queue_name}"
        # where a worker moves a job it took, until its work-horse adds it to the
        # started registry (a fork later: long enough for an upload to slip through)
        self._taken_key = f"{self._queue_key}:intermediate"
        self._started = StartedJobRegistry(queue_name, connection=redis)
        self.policies = policies or Policies(TenantPolicy())
        self.redis_admit_fraction = redis_admit_fraction
        self._memory: tuple[float, bool] = (0.0, False)  # (checked at, full)

    def active(self) -> int:
        return (
            int(self.redis.llen(self._queue_key))
            + int(self.redis.llen(self._taken_key))
            # no cleanup: RQ's count() would run the abandoned-job handling here, in
            # the API, without the workers' hooks that record it (worker.hooks)
            + int(self._started.get_job_count(cleanup=False))
        )

    def client_active(self, client: str) -> int:
        return int(self._count(keys=[client_jobs_key(client)], args=[keys.job("")]))

    def admit(self, client: str) -> None:
        """Raise TooManyJobs when a new job would exceed a bound."""
        if self.max_per_client > 0:
            n = self.client_active(client)
            if n >= self.max_per_client:
                raise TooManyJobs("client", n, self.max_per_client, self.retry_after_s)
        if self.max_active > 0:
            n = self.active()
            if n >= self.max_active:
                raise TooManyJobs("global", n, self.max_active, self.retry_after_s)

    def check_quota(self, tenant: str, adding_bytes: int) -> None:
        """Raise QuotaExceeded when one more cloud of ``adding_bytes`` would not fit."""
        pol = self.policies.of(tenant)
        if not (pol.max_clouds or pol.max_bytes):
            return
        h = self.redis.hmget(keys.tenant_usage(tenant), ["clouds", "bytes"])
        clouds, nbytes = (int(x or 0) for x in h)
        if pol.max_clouds and clouds + 1 > pol.max_clouds:
            raise QuotaExceeded(tenant, "clouds", clouds, pol.max_clouds, 1)
        if pol.max_bytes and nbytes + adding_bytes > pol.max_bytes:
            raise QuotaExceeded(tenant, "bytes", nbytes, pol.max_bytes, adding_bytes)

    def check_redis_memory(self) -> None:
        """503 (store full) above the admit fraction of maxmemory; read once a second."""
        if self.redis_admit_fraction >= 1.0:
            return
        at, full = self._memory
        now = time.monotonic()
        if now - at > 1.0:
            info = self.redis.info("memory")
            limit = int(info.get("maxmemory") or 0)
            full = bool(limit) and int(info["used_memory"]) > self.redis_admit_fraction * limit
            self._memory = (now, full)
        if full:
            raise StoreFull()

    # -- reservations: uploads in flight, counted atomically -------------------
    def reserve(self, client: str) -> str:
        """A reservation token for one upload, or TooManyUploads / TooManyJobs."""
        token = secrets.token_hex(8)
        now = time.time()
        got = self._reserve(
            keys=[
                client_jobs_key(client),
                client_inflight_key(client),
                INFLIGHT_KEY,
                self._queue_key,
                self._started.key,
                self._taken_key,
            ],
            args=[
                keys.job(""),
                now,
                now + self.reservation_ttl_s,
                token,
                self.max_per_client,
                self.max_active,
                self.max_uploads_per_client,
                self.max_uploads,
            ],
        )
        reason = int(got[0])
        if reason == 0:
            return token
        n = int(got[1])
        if reason == 1:
            raise TooManyUploads("client", n, self.max_uploads_per_client, self.retry_after_s)
        if reason == 2:
            raise TooManyUploads("global", n, self.max_uploads, self.retry_after_s)
        if reason == 3:
            raise TooManyJobs("client", n, self.max_per_client, self.retry_after_s)
        raise TooManyJobs("global", n, self.max_active, self.retry_after_s)

    def release(self, client: str, token: str) -> None:
        """Give a reservation back (the upload ended without a new job)."""
        with self.redis.pipeline() as p:
            p.zrem(client_inflight_key(client), token)
            p.zrem(INFLIGHT_KEY, token)
            p.execute()

    def convert(self, client: str, token: str, job_id: str) -> None:
        """The reservation becomes the job's slot, in one step."""
        k = client_jobs_key(client)
        with self.redis.pipeline(transaction=True) as p:
            p.sadd(k, job_id)
            p.expire(k, 7 * 24 * 3600)
            p.zrem(client_inflight_key(client), token)
            p.zrem(INFLIGHT_KEY, token)
            p.execute()

    def in_flight(self, client: str | None = None) -> int:
        key = INFLIGHT_KEY if client is None else client_inflight_key(client)
        return int(self.redis.zcount(key, time.time(), "+inf"))

    def track(self, client: str, job_id: str) -> None:
        k = client_jobs_key(client)
        with self.redis.pipeline() as p:
            p.sadd(k, job_id)
            p.expire(k, 7 * 24 * 3600)
            p.execute()

    # -- deduplication ------------------------------------------------------
    def find_duplicate(
        self, client: str, sha256: str, params: dict[str, Any]
    ) -> tuple[str, str, str] | None:
        """``(cloud_id, job_id, status)`` of a live earlier upload of the same work."""
        if not self.dedup:
            return None
        raw = self.redis.get(dedup_key(client, sha256, params))
        if raw is None:
            return None
        cloud_id = raw.decode() if isinstance(raw, bytes) else str(raw)
        job_id = self.redis.hget(keys.cloud(cloud_id), "job_id")
        if not job_id:
            return None  # deleted since
        jid = job_id.decode() if isinstance(job_id, bytes) else str(job_id)
        status = self.redis.hget(keys.job(jid), "status")
        st = status.decode() if isinstance(status, bytes) else status
        if st not in ("queued", "running", "succeeded"):
            return None  # failed or canceled: the new upload gets a fresh try
        return cloud_id, jid, st

    def remember(self, client: str, sha256: str, params: dict[str, Any], cloud_id: str) -> None:
        if self.dedup:
            self.redis.set(dedup_key(client, sha256, params), cloud_id, ex=self.dedup_ttl_s)


# -- declared point counts, from the sniffed head ----------------------------
_PLY_VERTEX = re.compile(rb"^element\s+vertex\s+([0-9]+)\s*$", re.M)
_PCD_POINTS = re.compile(rb"^POINTS\s+([0-9]+)\s*$", re.M)
_OFF_COUNTS = re.compile(rb"\A\s*\S*OFF\s+(?:#[^\n]*\n\s*)*([0-9]+)\s+[0-9]+")

Sniffer = Callable[[bytes, "str | None"], str]


def declared_points(head: bytes, fmt: str) -> int | None:
    """The point count a PLY/PCD/OFF header declares within ``head`` (None if not seen).

    For a binary STL, its triangle count (the core bounds triangles by the point limit).
    """
    if fmt == "stl":
        binary = len(head) >= 84 and not looks_like_ascii_stl(head)
        return int.from_bytes(head[80:84], "little") if binary else None
    if fmt == "off":
        m = _OFF_COUNTS.search(head)
        return int(m.group(1)) if m else None
    if fmt == "ply":
        end = head.find(b"end_header")
        m = _PLY_VERTEX.search(head if end < 0 else head[:end])
    elif fmt == "pcd":
        m = _PCD_POINTS.search(head)
    else:
        return None
    if m is None:
        return None
    digits = m.group(1)
    # int() refuses over 4300 digits; anything over 18 is beyond every bound anyway
    return 10**18 if len(digits) > 18 else int(digits)


def capped_sniffer(sniff: Sniffer, max_points: int) -> Sniffer:
    """``sniff``, then 422 if the header declares more than ``max_points`` points."""

    def sniff_and_cap(head: bytes, filename: str | None) -> str:
        fmt = sniff(head, filename)
        n = declared_points(head, fmt)
        if n is not None and n > max_points:
            raise InvalidInput(
                f"The file declares {n} {'triangles' if fmt == 'stl' else 'points'}; "
                f"this server accepts at most {max_points}.",
                declared_points=n,
                max_points=max_points,
            )
        return fmt

    return sniff_and_cap


# -- slow request bodies ------------------------------------------------------
class BodyTimeoutMiddleware:
    """Cut off a request body that stalls (``idle_s``) or drags on (``total_s``).

    It wraps ``receive``: the handler reading the body gets ``RequestTimedOut``
    (408 problem+json through the error table), and the upload is discarded.
    """

    def __init__(self, app: ASGIApp, *, idle_s: float, total_s: float) -> None:
        self.app = app
        self.idle_s = idle_s
        self.total_s = total_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") not in ("POST", "PUT", "PATCH"):
            await self.app(scope, receive, send)
            return
        start = time.monotonic()
        body_done = False

        async def timed_receive() -> Message:
            nonlocal body_done
            if body_done:  # after the body: waiting for a disconnect, no limit
                return await receive()
            left = self.total_s - (time.monotonic() - start)
            if left <= 0:
                raise RequestTimedOut(f"The request body took longer than {self.total_s:.0f} s.")
            try:
                msg = await asyncio.wait_for(receive(), timeout=min(self.idle_s, left))
            except TimeoutError:
                raise RequestTimedOut(
                    f"The request body stalled (no data for {self.idle_s:.0f} s) or took "
                    f"longer than {self.total_s:.0f} s."
                ) from None
            if msg["type"] == "http.request" and not msg.get("more_body", False):
                body_done = True
            return msg

        await self.app(scope, timed_receive, send)


def sweep_stale_uploads(uploads: Path, idle_s: float) -> int:
    """Remove ``*.part`` files no one has written to for ``idle_s`` + 60 s.

    An API process killed mid-upload leaves its part file behind; a live upload
    writes at least every ``BODY_IDLE_TIMEOUT_S`` (else it is cut off), so an
    older file is an orphan, whichever API process (sharing DATA_DIR) owned it.
    """
    cutoff = time.time() - idle_s - 60
    n = 0
    for p in uploads.glob("*.part"):
        try:
            if p.stat().st_mtime < cutoff:
                p.unlink()
                n += 1
        except FileNotFoundError:
            pass
    if n:
        log.info("removed %d orphaned upload part file(s) from %s", n, uploads)
    return n
