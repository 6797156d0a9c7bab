"""Bounded storage: per-tenant policies, retention, usage recount and the orphan sweeper.

A tenant's ``TenantPolicy`` (settings ``RETENTION_DAYS``, ``RETENTION_MAX_CLOUDS``,
``TENANT_MAX_CLOUDS``, ``TENANT_MAX_BYTES``, overridden per tenant by
``TENANT_POLICY``) bounds what it stores in two ways:

* **quotas** (``max_clouds``, ``max_bytes``: uploads plus results) are refused
  by the API at upload time (507, ``service/admission.py``);
* **retention** (``keep_days``, ``keep_clouds``) is applied by ``maintain``,
  which the workers' maintenance pass runs (one worker at a time, under a Redis
  lock): a cloud older than ``keep_days``, or beyond the tenant's ``keep_clouds``
  newest, is deleted as ``DELETE /v1/clouds/{id}`` would: records, library
  entries and files.  A **pinned** cloud (``PATCH {"pinned": true}``, the
  library's reference clouds) is never removed, nor is one whose job is still
  queued or running.

``maintain`` also recounts each tenant's usage from the records (the counters
the API updates on upload and delete can drift when a delete races a job that
is storing its results), and sweeps what no record owns any more:

* ``clouds/<id>/`` whose cloud record is gone (an API process killed between
  adopting the upload and writing the records; a delete racing a store);
* ``clouds/.deleted-*`` (a delete killed between its rename and its rmtree);
* ``clouds/<id>/.results-*`` staging directories (an attempt killed while storing);
* ``uploads/*.part`` nobody wrote to for ``PART_IDLE_S``.

Everything swept is older than a grace period (``ORPHAN_GRACE_S``), so nothing
that a live request or job is still writing is ever taken.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from redis import Redis

from api_schemas.jobs import JobStatus

from . import keys
from .records import Records

log = logging.getLogger(__name__)

#: a cloud directory, staging or trash must be this old before the sweeper takes it
ORPHAN_GRACE_S = 600.0
#: an upload part file untouched this long is an orphan (uploads write at least
#: every BODY_IDLE_TIMEOUT_S, or are cut off)
PART_IDLE_S = 3600.0
MAINTENANCE_LOCK = f"{keys.PREFIX}:maintenance:lock"
#: the last pass's report, JSON (for operators and tests)
MAINTENANCE_REPORT = f"{keys.PREFIX}:maintenance:last"

_FIELDS = ("keep_days", "keep_clouds", "max_clouds", "max_bytes")


@dataclass(frozen=True)
class TenantPolicy:
    keep_days: float = 0.0  # 0: keep whatever the age
    keep_clouds: int = 0  # 0: keep all
    max_clouds: int = 0  # 0: no quota
    max_bytes: int = 0  # 0: no quota


@dataclass(frozen=True)
class Policies:
    default: TenantPolicy
    per_tenant: dict[str, TenantPolicy] = field(default_factory=dict)

    def of(self, tenant: str) -> TenantPolicy:
        return self.per_tenant.get(tenant, self.default)

    @classmethod
    def from_settings(cls, s: Any) -> Policies:
        default = TenantPolicy(
            keep_days=float(s.RETENTION_DAYS),
            keep_clouds=int(s.RETENTION_MAX_CLOUDS),
            max_clouds=int(s.TENANT_MAX_CLOUDS),
            max_bytes=int(s.TENANT_MAX_BYTES),
        )
        return cls(default, parse_overrides(s.TENANT_POLICY, default))


def parse_overrides(text: str | None, default: TenantPolicy) -> dict[str, TenantPolicy]:
    """``"tenant:key=value,key=value;tenant2:..."`` -> policies (defaults elsewhere)."""
    out: dict[str, TenantPolicy] = {}
    for part in (text or "").replace("\n", ";").split(";"):
        part = part.strip()
        if not part:
            continue
        tenant, sep, body = part.partition(":")
        if not sep or not tenant.strip():
            raise ValueError(f"TENANT_POLICY: expected tenant:key=value,..., got {part!r}")
        values: dict[str, Any] = {}
        for kv in body.split(","):
            k, eq, v = kv.strip().partition("=")
            if not eq or k not in _FIELDS:
                raise ValueError(f"TENANT_POLICY {tenant}: keys are {', '.join(_FIELDS)}")
            try:
                num = float(v)
            except ValueError:
                raise ValueError(f"TENANT_POLICY {tenant}: {k} must be a number") from None
            if num < 0:
                raise ValueError(f"TENANT_POLICY {tenant}: {k} must be >= 0")
            values[k] = num if k == "keep_days" else int(num)
        out[tenant.strip()] = replace(default, **values)
    return out


@dataclass
class Report:
    expired: int = 0
    swept: dict[str, int] = field(default_factory=dict)
    tenants: dict[str, tuple[int, int]] = field(default_factory=dict)  # clouds, bytes


def _age_s(created_at: str, now: float) -> float:
    return now - datetime.fromisoformat(created_at).astimezone(UTC).timestamp()


def apply_retention(records: Records, store: Any, policies: Policies, now: float) -> int:
    """Delete the clouds retention no longer keeps; returns how many."""
    n = 0
    for tenant in records.tenants():
        pol = policies.of(tenant)
        if not (pol.keep_days or pol.keep_clouds):
            continue
        ids = records.ids(tenant)
        kept = 0  # unpinned clouds kept so far, newest first
        for start in range(0, len(ids), 500):
            for rec, job in records.get_many(ids[start : start + 500]):
                if rec.pinned:  # kept, and not counted against keep_clouds
                    continue
                if job.status in (JobStatus.QUEUED, JobStatus.RUNNING):
                    kept += 1  # not removed under a running job; it counts, though
                    continue
                too_old = pol.keep_days and _age_s(rec.created_at, now) > pol.keep_days * 86400
                too_many = pol.keep_clouds and kept >= pol.keep_clouds
                if too_old or too_many:
                    if records.delete(rec):
                        store.delete(rec.cloud_id)
                        n += 1
                        log.info("retention: deleted cloud %s of tenant %s", rec.cloud_id, tenant)
                else:
                    kept += 1
    return n


def recount_usage(records: Records) -> dict[str, tuple[int, int]]:
    """Set every tenant's usage counters to what its records add up to."""
    out: dict[str, tuple[int, int]] = {}
    for tenant in records.tenants():
        ids = records.ids(tenant)
        clouds = nbytes = 0
        for start in range(0, len(ids), 500):
            for rec, _ in records.get_many(ids[start : start + 500]):
                clouds += 1
                nbytes += records.stored_bytes(rec)
        records.redis.hset(keys.tenant_usage(tenant), mapping={"clouds": clouds, "bytes": nbytes})
        out[tenant] = (clouds, nbytes)
    return out


def _old(p: Path, now: float, grace: float) -> bool:
    try:
        return now - p.lstat().st_mtime > grace
    except FileNotFoundError:
        return False


def sweep_orphans(
    redis: Redis, root: Path, now: float, *, grace_s: float = ORPHAN_GRACE_S
) -> dict[str, int]:
    """Remove what no record owns under a DirectoryStore's ``root`` (see the module doc)."""
    counts = {"cloud_dirs": 0, "deleted": 0, "staging": 0, "parts": 0}
    clouds, uploads = root / "clouds", root / "uploads"
    if clouds.is_dir():
        for d in clouds.iterdir():
            if d.name.startswith(".deleted-"):
                if _old(d, now, grace_s):
                    shutil.rmtree(d, ignore_errors=True)
                    counts["deleted"] += 1
                continue
            if not d.is_dir() or d.name.startswith("."):
                continue
            if not redis.exists(keys.cloud(d.name)):
                if _old(d, now, grace_s):
                    trash = clouds / f".deleted-{d.name}-sweep"
                    with contextlib.suppress(FileNotFoundError, OSError):
                        os.replace(d, trash)
                        shutil.rmtree(trash, ignore_errors=True)
                        counts["cloud_dirs"] += 1
                continue
            for staging in d.glob(".results-*"):
                if _old(staging, now, grace_s):
                    shutil.rmtree(staging, ignore_errors=True)
                    counts["staging"] += 1
    if uploads.is_dir():
        for p in uploads.glob("*.part"):
            if _old(p, now, max(grace_s, PART_IDLE_S)):
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
                    counts["parts"] += 1
    if any(counts.values()):
        log.info("sweeper removed %s under %s", counts, root)
    return counts


def maintain(
    redis: Redis,
    store: Any,
    policies: Policies,
    *,
    interval_s: float,
    now: float | None = None,
    grace_s: float = ORPHAN_GRACE_S,
) -> Report | None:
    """One pass of retention, usage recount and sweeping, if no other worker holds
    the lock for this interval; None when another one does."""
    if not redis.set(MAINTENANCE_LOCK, "1", nx=True, ex=max(1, int(interval_s) - 1)):
        return None
    now = time.time() if now is None else now
    records = Records(redis)
    rep = Report()
    rep.expired = apply_retention(records, store, policies, now)
    rep.tenants = recount_usage(records)
    root = getattr(store, "root", None)
    if root is not None:
        rep.swept = sweep_orphans(redis, Path(root), now, grace_s=grace_s)
    redis.set(
        MAINTENANCE_REPORT,
        json.dumps({"at": now, "expired": rep.expired, "swept": rep.swept, "tenants": rep.tenants}),
    )
    return rep
