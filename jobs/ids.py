"""Identifiers: a kind prefix, 12 hex digits of milliseconds, 10 random hex digits.

Time first, fixed width, so that sorting ids sorts by creation (the cloud index
and its cursors rely on it) and ids made in the same millisecond still differ.
"""

from __future__ import annotations

import hashlib
import re
import secrets
import time

_ID = re.compile(r"(cld|job)_[0-9a-f]{22}")


def new_id(kind: str) -> str:
    return f"{kind}_{int(time.time() * 1000):012x}{secrets.token_hex(5)}"


def new_cloud_id() -> str:
    return new_id("cld")


def new_job_id() -> str:
    return new_id("job")


def is_valid(value: str, kind: str) -> bool:
    """True when ``value`` is an id of ``kind`` ("cld" or "job")."""
    m = _ID.fullmatch(value)  # not match + "$": "$" also matches before a final newline
    return m is not None and m.group(1) == kind


def part_ids(cloud_id: str, index: int) -> tuple[str, str]:
    """The cloud and job ids of part ``index`` of the scan ``cloud_id`` (keep_parts=separate).

    Derived, not drawn: a retried split names the same parts (it finds them instead of
    making them twice), and the same scan always has the same part ids.  The scan's
    time digits come first, so parts sort with their scan; the rest is a hash."""
    stamp = cloud_id[4:16]
    digest = hashlib.sha256(f"{cloud_id}/part/{index}".encode()).hexdigest()
    return f"cld_{stamp}{digest[:10]}", f"job_{stamp}{digest[10:20]}"
