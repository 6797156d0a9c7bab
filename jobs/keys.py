"""Every Redis key hks-service writes, in one place.

RQ keeps its own keys under ``rq:`` (queue, registries, job hashes); we only
name the queue.  Everything of ours lives under ``hks:``.
"""

from __future__ import annotations

PREFIX = "hks"

#: the RQ queue analysis jobs go through
QUEUE = "hks-analysis"

#: sorted set of all cloud ids, every score 0: ids are time-ordered, so the
#: lexicographic order is the creation order and a cursor is just the last id
CLOUD_INDEX = f"{PREFIX}:clouds"

#: set of the tenants that have (or had) clouds
TENANTS = f"{PREFIX}:tenants"

#: set once the records of before tenants have been given the default tenant
TENANTS_MIGRATED = f"{PREFIX}:tenants:migrated"


def tenant_clouds(tenant: str) -> str:
    """Sorted set like ``CLOUD_INDEX``, of one tenant's clouds (its listing)."""
    return f"{PREFIX}:tenant:{tenant}:clouds"


def tenant_usage(tenant: str) -> str:
    """Hash: ``bytes`` (uploads + results) and ``clouds`` a tenant stores (quotas)."""
    return f"{PREFIX}:tenant:{tenant}:usage"


def job(job_id: str) -> str:
    """Hash: the job record (status, stage, progress, attempts, error, times)."""
    return f"{PREFIX}:job:{job_id}"


def cloud(cloud_id: str) -> str:
    """Hash: the cloud record (name, upload, params, summary of the analysis)."""
    return f"{PREFIX}:cloud:{cloud_id}"


def idempotency(digest: str) -> str:
    """String: JSON {cloud_id, job_id, fingerprint} of the first request with that key."""
    return f"{PREFIX}:idem:{digest}"


#: key probed by /readyz to prove Redis accepts writes (noeviction + maxmemory
#: can make a reachable Redis refuse them)
READY_PROBE = f"{PREFIX}:ready-probe"

#: the similarity library (jobs/library.py): hash cloud id -> JSON {name, descriptor}
#: of every succeeded cloud that has a global descriptor, hash cloud id -> JSON list
#: of its labels, and a counter bumped on every change of either (API caches key on it)
LIBRARY_DESCRIPTORS = f"{PREFIX}:library:descriptors"
LIBRARY_LABELS = f"{PREFIX}:library:labels"
LIBRARY_VERSION = f"{PREFIX}:library:version"
