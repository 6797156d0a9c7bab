"""Job and cloud records in Redis.

A job record is a hash of plain strings (``""`` stands for null); every change
of ``status`` goes through one Lua script that checks the current status first,
so that the service (cancel), the work-horse (progress, result) and the
worker's failure hooks can race without ever moving a job out of a terminal
state or recreating a record that a delete removed.

The cloud index is a sorted set with all scores 0 over time-ordered ids: a page
is one ``ZRANGE ... BYLEX REV LIMIT``, and the cursor is the last id returned,
so pages stay stable while clouds are added or deleted.  Every cloud belongs to
a tenant (``tenant`` on the cloud and job records; records written before
tenants are given ``DEFAULT_TENANT`` once, by ``migrate_tenants``), and each
tenant has an index of its own, which its listing reads.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, TypeVar

from redis import Redis
from redis.client import Pipeline

from api_schemas.jobs import JobStatus

from . import keys, library
from .errors import redis_full

log = logging.getLogger(__name__)

#: the tenant of records made before tenants (and of an open API)
DEFAULT_TENANT = "default"

# KEYS[1] job hash, KEYS[2] (optional) another hash written in the same step.
# ARGV[1] allowed current statuses, comma-separated; ARGV[2] a field to HINCRBY
# by one ("" for none); ARGV[3] n = number of job field/value pairs that follow;
# then n pairs for KEYS[1], then pairs for KEYS[2] (only if it exists).
_TRANSITION = """
local cur = redis.call('HGET', KEYS[1], 'status')
if not cur then return 0 end
local ok = false
for s in string.gmatch(ARGV[1], '[^,]+') do
  if s == cur then ok = true end
end
if not ok then return 0 end
if ARGV[2] ~= '' then redis.call('HINCRBY', KEYS[1], ARGV[2], 1) end
local n = tonumber(ARGV[3])
if n > 0 then redis.call('HSET', KEYS[1], unpack(ARGV, 4, 3 + 2 * n)) end
if #KEYS > 1 and #ARGV > 3 + 2 * n and redis.call('EXISTS', KEYS[2]) == 1 then
  redis.call('HSET', KEYS[2], unpack(ARGV, 4 + 2 * n))
end
return 1
"""


# KEYS[1] a hash; ARGV field/value pairs, written only if the hash exists
_SET_IF_EXISTS = """
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
redis.call('HSET', KEYS[1], unpack(ARGV))
return 1
"""


# KEYS[1] a hash; ARGV[1] field, ARGV[2] value: set if the hash exists and the
# field does not; returns whether it did
_SETNX_IF_EXISTS = """
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
return redis.call('HSETNX', KEYS[1], ARGV[1], ARGV[2])
"""


T = TypeVar("T")


def when_not_full(call: Callable[[], T], wait_s: float) -> T:
    """``call()``, retried for up to ``wait_s`` while Redis refuses it for being full."""
    deadline = time.monotonic() + wait_s
    pause = 0.2
    while True:
        try:
            return call()
        except Exception as e:
            if not redis_full(e) or time.monotonic() + pause > deadline:
                raise
            log.warning("redis is full: a write waits %.1f s for memory", pause)
            time.sleep(pause)
            pause = min(pause * 2, 5.0)


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _s(v: bytes | str | None) -> str:
    if v is None:
        return ""
    return v.decode() if isinstance(v, bytes) else v


def _encode(fields: Mapping[str, Any]) -> list[str]:
    out: list[str] = []
    for k, v in fields.items():
        out += [k, "" if v is None else str(v)]
    return out


@dataclass(frozen=True)
class JobRecord:
    job_id: str
    cloud_id: str
    status: JobStatus
    stage: str | None
    progress: float
    error_code: str | None
    error_detail: str | None
    attempts: int
    created_at: str
    started_at: str | None
    finished_at: str | None
    worker: str | None
    #: None for a job made before tenants (then the cloud's tenant decides)
    tenant: str | None = None

    @property
    def terminal(self) -> bool:
        return self.status in (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELED)

    @classmethod
    def from_hash(cls, h: Mapping[str, str]) -> JobRecord:
        def opt(k: str) -> str | None:
            return h.get(k) or None

        return cls(
            job_id=h["job_id"],
            cloud_id=h["cloud_id"],
            status=JobStatus(h["status"]),
            stage=opt("stage"),
            progress=float(h.get("progress") or 0.0),
            error_code=opt("error_code"),
            error_detail=opt("error_detail"),
            attempts=int(h.get("attempts") or 0),
            created_at=h["created_at"],
            started_at=opt("started_at"),
            finished_at=opt("finished_at"),
            worker=opt("worker"),
            tenant=opt("tenant"),
        )


@dataclass(frozen=True)
class CloudRecord:
    cloud_id: str
    job_id: str
    name: str | None
    created_at: str
    filename: str | None
    format: str
    size_bytes: int
    sha256: str
    params: dict[str, Any]
    summary: dict[str, Any] | None = None
    idempotency_key: str | None = None
    tenant: str = DEFAULT_TENANT
    #: kept by retention whatever its age (a reference cloud of the library)
    pinned: bool = False
    #: a part of a scan split with keep_parts="separate": the scan's cloud and the
    #: part's index there (0 the largest); None for an upload
    parent_id: str | None = None
    part_index: int | None = None

    @classmethod
    def from_hash(cls, h: Mapping[str, str]) -> CloudRecord:
        return cls(
            cloud_id=h["cloud_id"],
            job_id=h["job_id"],
            name=h.get("name") or None,
            created_at=h["created_at"],
            filename=h.get("filename") or None,
            format=h["format"],
            size_bytes=int(h["size_bytes"]),
            sha256=h["sha256"],
            params=json.loads(h["params"]),
            summary=json.loads(h["summary"]) if h.get("summary") else None,
            idempotency_key=h.get("idempotency_key") or None,
            tenant=h.get("tenant") or DEFAULT_TENANT,
            pinned=h.get("pinned") == "1",
            parent_id=h.get("parent_id") or None,
            part_index=int(h["part_index"]) if h.get("part_index") else None,
        )

    def to_hash(self) -> dict[str, str]:
        d: dict[str, Any] = {
            "cloud_id": self.cloud_id,
            "job_id": self.job_id,
            "name": self.name,
            "created_at": self.created_at,
            "filename": self.filename,
            "format": self.format,
            "size_bytes": self.size_bytes,
            "sha256": self.sha256,
            "params": json.dumps(self.params),
            "summary": json.dumps(self.summary) if self.summary is not None else None,
            "idempotency_key": self.idempotency_key,
            "tenant": self.tenant,
            "pinned": "1" if self.pinned else "0",
            "parent_id": self.parent_id,
            "part_index": self.part_index,
        }
        return {k: "" if v is None else str(v) for k, v in d.items()}


class Records:
    """Reads and writes job and cloud records; one instance per Redis client.

    ``oom_wait_s``: how long a state change waits for a full Redis (at
    ``maxmemory``, noeviction) to accept it again.  The API uses 0 (the client
    gets a 503 at once); the workers wait, so that a job that computed its result
    while Redis was full still records it once memory frees, instead of failing
    or being left ``running``."""

    def __init__(self, redis: Redis, *, oom_wait_s: float = 0.0) -> None:
        self.redis = redis
        self.oom_wait_s = oom_wait_s
        self._transition = redis.register_script(_TRANSITION)
        self._set_if_exists = redis.register_script(_SET_IF_EXISTS)
        self._adopt = redis.register_script(_SETNX_IF_EXISTS)

    # -- creation and reads -------------------------------------------------
    def add(self, cloud: CloudRecord, pipe: Pipeline) -> None:
        """Queue the commands creating a cloud, its job (queued) and its index entry."""
        pipe.hset(keys.cloud(cloud.cloud_id), mapping=cloud.to_hash())  # type: ignore[arg-type]
        job = {
            "job_id": cloud.job_id,
            "cloud_id": cloud.cloud_id,
            "status": JobStatus.QUEUED.value,
            "progress": "0",
            "attempts": "0",
            "created_at": cloud.created_at,
            "tenant": cloud.tenant,
        }
        pipe.hset(keys.job(cloud.job_id), mapping=job)  # type: ignore[arg-type]
        pipe.zadd(keys.CLOUD_INDEX, {cloud.cloud_id: 0})
        pipe.zadd(keys.tenant_clouds(cloud.tenant), {cloud.cloud_id: 0})
        pipe.sadd(keys.TENANTS, cloud.tenant)
        pipe.hincrby(keys.tenant_usage(cloud.tenant), "clouds", 1)
        pipe.hincrby(keys.tenant_usage(cloud.tenant), "bytes", cloud.size_bytes)

    def get_job(self, job_id: str) -> JobRecord | None:
        h = self.redis.hgetall(keys.job(job_id))
        return JobRecord.from_hash({_s(k): _s(v) for k, v in h.items()}) if h else None

    def get_cloud(self, cloud_id: str) -> CloudRecord | None:
        h = self.redis.hgetall(keys.cloud(cloud_id))
        return CloudRecord.from_hash({_s(k): _s(v) for k, v in h.items()}) if h else None

    def get_many(self, cloud_ids: Iterable[str]) -> list[tuple[CloudRecord, JobRecord]]:
        """Clouds and their jobs in two round trips (ones deleted meanwhile are skipped)."""
        ids = list(cloud_ids)
        with self.redis.pipeline(transaction=False) as p:
            for cid in ids:
                p.hgetall(keys.cloud(cid))
            clouds = [
                CloudRecord.from_hash({_s(k): _s(v) for k, v in h.items()})
                for h in p.execute()
                if h
            ]
        with self.redis.pipeline(transaction=False) as p:
            for c in clouds:
                p.hgetall(keys.job(c.job_id))
            jobs = p.execute()
        return [
            (c, JobRecord.from_hash({_s(k): _s(v) for k, v in h.items()}))
            for c, h in zip(clouds, jobs, strict=True)
            if h
        ]

    def page(
        self, limit: int, cursor: str | None, tenant: str | None = None
    ) -> tuple[list[str], str | None]:
        """Cloud ids, newest first, after ``cursor`` (of ``tenant``, or of all
        tenants for None); and the cursor of the next page."""
        top = f"({cursor}" if cursor else "+"
        index = keys.CLOUD_INDEX if tenant is None else keys.tenant_clouds(tenant)
        raw = self.redis.zrange(index, top, "-", bylex=True, desc=True, offset=0, num=limit + 1)
        ids = [_s(x) for x in raw]  # type: ignore[arg-type]
        more = len(ids) > limit
        ids = ids[:limit]
        return ids, (ids[-1] if more and ids else None)

    # -- state changes ------------------------------------------------------
    def transition(
        self,
        job_id: str,
        to: JobStatus | None,
        *,
        allowed: Iterable[JobStatus],
        incr_attempts: bool = False,
        cloud: Mapping[str, Any] | None = None,
        cloud_id: str | None = None,
        **fields: Any,
    ) -> bool:
        """Set ``fields`` (and ``status=to``) only if the job's status is in ``allowed``.

        ``cloud`` fields are written to the cloud hash in the same atomic step
        (only if that hash still exists).  Returns whether the change happened.
        """
        if to is not None:
            fields["status"] = to.value
        job_pairs = _encode(fields)
        argv = [
            ",".join(s.value for s in allowed),
            "attempts" if incr_attempts else "",
            str(len(job_pairs) // 2),
            *job_pairs,
        ]
        keys_ = [keys.job(job_id)]
        if cloud:
            assert cloud_id is not None
            keys_.append(keys.cloud(cloud_id))
            argv += _encode(cloud)
        return bool(when_not_full(lambda: self._transition(keys=keys_, args=argv), self.oom_wait_s))

    def set_progress(self, job_id: str, stage: str, progress: float) -> bool:
        return self.transition(
            job_id, None, allowed=[JobStatus.RUNNING], stage=stage, progress=f"{progress:.4f}"
        )

    def delete(self, cloud: CloudRecord) -> bool:
        """Remove a cloud's records; False when another caller removed them first
        (then this one must not count the cloud out of its tenant's usage again)."""
        # only commands that free memory in the MULTI: a delete must work when
        # Redis is full (that is how memory is freed); the counters after it may
        # then fail, and the maintenance pass recounts usage
        with self.redis.pipeline() as p:
            p.delete(keys.cloud(cloud.cloud_id), keys.job(cloud.job_id))
            if cloud.idempotency_key:
                p.delete(cloud.idempotency_key)
            p.zrem(keys.CLOUD_INDEX, cloud.cloud_id)
            p.zrem(keys.tenant_clouds(cloud.tenant), cloud.cloud_id)
            library.forget(p, cloud.cloud_id)
            removed = p.execute()[0]
        try:
            library.bump(self.redis)
            if removed:
                self.add_usage(cloud.tenant, clouds=-1, nbytes=-self.stored_bytes(cloud))
        except Exception as e:
            if not redis_full(e):
                raise
            log.warning("redis is full: usage of %s recounted at the next pass", cloud.tenant)
        return bool(removed)

    def ids(self, tenant: str | None = None) -> list[str]:
        """Every cloud id (of ``tenant``, or of all), newest first."""
        index = keys.CLOUD_INDEX if tenant is None else keys.tenant_clouds(tenant)
        raw = self.redis.zrange(index, "+", "-", bylex=True, desc=True)
        return [_s(x) for x in raw]  # type: ignore[arg-type]

    # -- tenants ------------------------------------------------------------
    def stored_bytes(self, cloud: CloudRecord) -> int:
        """What a cloud counts against its tenant's quota: upload + results."""
        return cloud.size_bytes + int(((cloud.summary or {}).get("stored_bytes")) or 0)

    def add_usage(self, tenant: str, *, clouds: int = 0, nbytes: int = 0) -> None:
        with self.redis.pipeline(transaction=False) as p:
            if clouds:
                p.hincrby(keys.tenant_usage(tenant), "clouds", clouds)
            if nbytes:
                p.hincrby(keys.tenant_usage(tenant), "bytes", nbytes)
            p.execute()

    def usage(self, tenant: str) -> tuple[int, int]:
        """``(clouds, bytes)`` a tenant stores."""
        h = self.redis.hmget(keys.tenant_usage(tenant), ["clouds", "bytes"])
        return int(_s(h[0]) or 0), int(_s(h[1]) or 0)

    def tenants(self) -> list[str]:
        return sorted(_s(t) for t in self.redis.smembers(keys.TENANTS))

    def set_pinned(self, cloud_id: str, pinned: bool) -> bool:
        """Pin or unpin a cloud (only while its record exists)."""
        value = "1" if pinned else "0"
        return bool(self._set_if_exists(keys=[keys.cloud(cloud_id)], args=["pinned", value]))

    def migrate_tenants(self) -> int:
        """Give records made before tenants the default tenant (once; idempotent).

        Their clouds go into the default tenant's index and usage; a second API
        process doing the same at the same time changes nothing (HSETNX, ZADD)."""
        if self.redis.exists(keys.TENANTS_MIGRATED):
            return 0
        n = 0
        for cid in self.ids():
            if self._adopt(keys=[keys.cloud(cid)], args=["tenant", DEFAULT_TENANT]):
                rec = self.get_cloud(cid)
                if rec is None:
                    continue
                with self.redis.pipeline() as p:
                    p.hsetnx(keys.job(rec.job_id), "tenant", DEFAULT_TENANT)
                    p.zadd(keys.tenant_clouds(DEFAULT_TENANT), {cid: 0})
                    p.sadd(keys.TENANTS, DEFAULT_TENANT)
                    p.execute()
                self.add_usage(DEFAULT_TENANT, clouds=1, nbytes=self.stored_bytes(rec))
                n += 1
        self.redis.set(keys.TENANTS_MIGRATED, "1")
        return n
