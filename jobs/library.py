"""The similarity library in Redis: global descriptors and labels of the stored clouds.

The worker publishes a cloud's descriptor when its job has succeeded; labels are
set on upload or by ``PATCH /v1/clouds/{id}``; a delete forgets both
(``Records.delete``).  Every change bumps ``keys.LIBRARY_VERSION`` in the same
atomic step, so an API process can keep the whole library as a matrix in memory
and check one counter per request instead of reading 1,000 descriptors.

Publishing and labelling only happen while the cloud's record exists (one Lua
step each), so a cloud deleted while its job was finishing leaves nothing here.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from redis import Redis
from redis.client import Pipeline

from . import keys

# KEYS[1] cloud hash, KEYS[2] library hash, KEYS[3] version; ARGV[1] cloud id,
# ARGV[2] value ("" deletes the field)
_SET_IF_CLOUD = """
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
if ARGV[2] == '' then
  redis.call('HDEL', KEYS[2], ARGV[1])
else
  redis.call('HSET', KEYS[2], ARGV[1], ARGV[2])
end
redis.call('INCR', KEYS[3])
return 1
"""


def _s(v: bytes | str) -> str:
    return v.decode() if isinstance(v, bytes) else v


def _set_if_cloud(redis: Redis, library_key: str, cloud_id: str, value: str) -> bool:
    script = redis.register_script(_SET_IF_CLOUD)
    return bool(
        script(
            keys=[keys.cloud(cloud_id), library_key, keys.LIBRARY_VERSION], args=[cloud_id, value]
        )
    )


def publish_descriptor(
    redis: Redis,
    cloud_id: str,
    name: str | None,
    descriptor: dict[str, Any],
    tenant: str | None = None,
) -> bool:
    """Add a succeeded cloud's descriptor; False (and nothing written) if it was deleted.

    The entry carries the cloud's tenant: a caller's library is its tenant's
    entries (an entry without one is of the default tenant)."""
    value = json.dumps({"name": name, "descriptor": descriptor, "tenant": tenant})
    return _set_if_cloud(redis, keys.LIBRARY_DESCRIPTORS, cloud_id, value)


def set_labels(redis: Redis, cloud_id: str, labels: list[str]) -> bool:
    """Replace a cloud's labels (an empty list removes them); False if it does not exist."""
    return _set_if_cloud(redis, keys.LIBRARY_LABELS, cloud_id, json.dumps(labels) if labels else "")


def get_labels(redis: Redis, cloud_id: str) -> list[str]:
    raw = redis.hget(keys.LIBRARY_LABELS, cloud_id)
    return list(json.loads(_s(raw))) if raw else []


def forget(pipe: Pipeline, cloud_id: str) -> None:
    """Queue the commands removing a cloud from the library (with its record's
    delete); ``bump`` the version after it.  Apart, because a delete must work
    in a full Redis, and INCR is refused there (HDEL is not)."""
    pipe.hdel(keys.LIBRARY_DESCRIPTORS, cloud_id)
    pipe.hdel(keys.LIBRARY_LABELS, cloud_id)


def bump(redis: Redis) -> None:
    """Tell the API caches the library changed."""
    redis.incr(keys.LIBRARY_VERSION)


def version(redis: Redis) -> int:
    raw = redis.get(keys.LIBRARY_VERSION)
    return int(_s(raw)) if raw else 0


@dataclass(frozen=True)
class LibraryData:
    version: int
    #: cloud id -> the raw JSON {"name", "descriptor"} (GlobalDescriptor.as_dict()),
    #: left unparsed so that a cache re-parses only the entries that changed
    entries: dict[str, bytes]
    labels: dict[str, list[str]]


def parse_entry(raw: bytes | str) -> dict[str, Any]:
    value: dict[str, Any] = json.loads(raw)
    return value


def load(redis: Redis) -> LibraryData:
    """The whole library.  The version is read first: if a change lands between the
    reads the data are newer than the version, and the next check reloads."""
    v = version(redis)
    with redis.pipeline(transaction=False) as p:
        p.hgetall(keys.LIBRARY_DESCRIPTORS)
        p.hgetall(keys.LIBRARY_LABELS)
        raw_d, raw_l = p.execute()
    entries = {_s(k): x if isinstance(x, bytes) else x.encode() for k, x in raw_d.items()}
    labels = {_s(k): list(json.loads(_s(x))) for k, x in raw_l.items()}
    return LibraryData(version=v, entries=entries, labels=labels)
