"""Per-station API keys (``X-API-Key``), stored hashed, compared in constant time;
each key belongs to a tenant (a factory) and has a role.

Keys are random (``python -m service.auth new <name>`` makes one: 32 bytes from
``secrets``, 256 bits of entropy) and the server stores only their SHA-256.  A
slow password hash (scrypt, argon2) protects *low*-entropy secrets against
guessing; against a 256-bit random key a single SHA-256 is already out of reach
of any search, and it costs microseconds per request where scrypt would cost
tens of milliseconds of CPU on every call: on a small box that is a
denial-of-service lever for anyone who can send requests with made-up keys.

Configuration (settings): ``API_KEYS`` = entries separated by commas or
newlines, and/or ``API_KEYS_FILE`` (one entry a line, ``#`` comments).  An entry
is ``name:sha256hex:tenant:role``; the older ``name:sha256hex`` still works and
means tenant ``default``, role ``station``.  ``REQUIRE_API_KEYS=true`` (set in
docker-compose.yml) makes ``create_app`` refuse to start without keys;
otherwise no keys means an *open* API, which is said loudly in the log
(``make run`` for local use: one implicit tenant, ``default``, and every
caller is its admin).  The key file is re-read when it changes (checked at
most every ``RELOAD_S``), so ``python -m service.auth revoke`` takes effect
without a restart.

Roles (``Role``): a **station** uploads, reads, labels and deletes its
tenant's clouds; a **reader** only reads them (GET, and ``POST
/v1/similarity``, which writes nothing); an **admin** does everything, on
every tenant's clouds.  What a caller may see is decided in
``service/views.py`` (``visible``): another tenant's cloud or job answers 404,
exactly as one that does not exist, never a 403 that would confirm it.

The presented key is hashed, and its digest compared with *every* stored digest
by ``hmac.compare_digest`` (no early exit), so timing says nothing about which
or how many bytes matched.  Keys are never logged: only the key's name is, and
the name is what per-client limits, Idempotency-Keys and deduplication count
by (``client_id``); with an open API the client is its remote address.

Open paths (no key): liveness/readiness (probes), metrics (the scraper) and the
API documentation.  Everything under ``/v1`` needs a key.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import logging
import os
import re
import secrets
import sys
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

from starlette.types import ASGIApp, Receive, Scope, Send

log = logging.getLogger(__name__)

HEADER = "x-api-key"
OPEN_PATHS = frozenset({"/healthz", "/readyz", "/metrics", "/docs", "/redoc", "/openapi.json"})
#: the docs pages' scripts and styles (service/docs.py), as open as the pages
OPEN_PREFIX = "/docs/assets/"
# the viewer page holds no data (its requests carry the key from the URL fragment,
# which a browser cannot put in a header when it opens a page): served without a
# key, but then without looking the cloud up (no unauthenticated existence check)
VIEW_PATH = re.compile(r"/v1/clouds/[A-Za-z0-9_]{1,64}/view")
UNAUTHENTICATED_VIEW = "unauthenticated_view"
_NAME = re.compile(r"[A-Za-z0-9_.@-]{1,64}")
_TENANT = re.compile(r"[A-Za-z0-9_.-]{1,64}")
_HEX = re.compile(r"[0-9a-f]{64}")
#: keys longer than this are not ours; refused before hashing
MAX_KEY_CHARS = 256
#: the tenant of ``name:sha256hex`` entries and of an open API
DEFAULT_TENANT = "default"
#: how often the key file's mtime is looked at
RELOAD_S = 2.0


class Role(StrEnum):
    STATION = "station"
    READER = "reader"
    ADMIN = "admin"


@dataclass(frozen=True)
class Caller:
    """Who sent a request: the client (key name, or ``addr:<ip>`` when open), its
    tenant and role.  ``NOBODY`` (no key on an open path) sees no cloud at all."""

    client: str
    tenant: str | None
    role: Role | None

    @property
    def admin(self) -> bool:
        return self.role == Role.ADMIN

    def may_write(self) -> bool:
        return self.role in (Role.STATION, Role.ADMIN)


NOBODY = Caller("nobody", None, None)
CALLER = "hks_caller"


@dataclass(frozen=True)
class KeyEntry:
    name: str
    digest: bytes
    tenant: str
    role: Role

    def line(self) -> str:
        return f"{self.name}:{self.digest.hex()}:{self.tenant}:{self.role.value}"


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class KeyRing:
    """Names, SHA-256 digests, tenants and roles of the accepted keys."""

    entries: tuple[KeyEntry, ...]

    @classmethod
    def parse(cls, text: str | None, file: Path | None = None) -> KeyRing:
        lines: list[str] = []
        if text:
            lines += re.split(r"[,\n]", text)
        if file is not None:
            lines += file.read_text().splitlines()
        entries: list[KeyEntry] = []
        for i, raw in enumerate(lines):
            line = raw.split("#", 1)[0].strip()
            if line:
                entries.append(_parse_entry(i, line))
        names = [e.name for e in entries]
        if len(set(names)) != len(names):
            raise ValueError("API key names must be unique")
        return cls(tuple(entries))

    def __bool__(self) -> bool:
        return bool(self.entries)

    def identify(self, key: str | None) -> str | None:
        """Name of the key, or None; constant time in which entry matches."""
        entry = self.lookup(key)
        return entry.name if entry else None

    def lookup(self, key: str | None) -> KeyEntry | None:
        """The key's entry, or None; constant time in which entry matches."""
        if not key or len(key) > MAX_KEY_CHARS:
            return None
        digest = hashlib.sha256(key.encode("utf-8", "replace")).digest()
        found: KeyEntry | None = None
        for entry in self.entries:
            if hmac.compare_digest(digest, entry.digest):
                found = entry
        return found


def _parse_entry(i: int, line: str) -> KeyEntry:
    parts = [p.strip() for p in line.split(":")]
    # the errors name the entry by position only: a pasted raw key must not end up in a log
    if len(parts) not in (2, 3, 4) or not _NAME.fullmatch(parts[0]):
        raise ValueError(f"API key entry {i + 1}: expected name:sha256hex[:tenant[:role]]")
    name, digest = parts[0], parts[1].lower()
    if not _HEX.fullmatch(digest):
        raise ValueError(
            f"API key entry {i + 1} ({name}): the hash must be 64 hex digits "
            "(the SHA-256 of the key; see `python -m service.auth new`)"
        )
    tenant = parts[2] if len(parts) > 2 else DEFAULT_TENANT
    if not _TENANT.fullmatch(tenant):
        raise ValueError(f"API key entry {i + 1} ({name}): bad tenant name {tenant!r}")
    try:
        role = Role(parts[3]) if len(parts) > 3 else Role.STATION
    except ValueError:
        raise ValueError(
            f"API key entry {i + 1} ({name}): role must be one of "
            + ", ".join(r.value for r in Role)
        ) from None
    return KeyEntry(name, bytes.fromhex(digest), tenant, role)


def _address(scope: Scope) -> str:
    client = scope.get("client")
    return f"addr:{client[0]}" if client else "addr:unknown"


def caller_of(scope: Scope) -> Caller:
    """The caller the middleware identified (``NOBODY`` when it identified none)."""
    caller = (scope.get("state") or {}).get(CALLER)
    return caller if isinstance(caller, Caller) else NOBODY


def client_id(scope: Scope) -> str:
    """Who sent the request: the key's name, or ``addr:<ip>`` on an open API."""
    caller = (scope.get("state") or {}).get(CALLER)
    return caller.client if isinstance(caller, Caller) else _address(scope)


class RingSource:
    """The key ring, re-read from ``API_KEYS_FILE`` when the file changes.

    A file that no longer parses keeps the last good ring (and says so in the
    log): a half-edited file must not lock every station out, nor open the API."""

    def __init__(self, text: str | None, file: Path | None, ring: KeyRing) -> None:
        self.text, self.file, self.ring = text, file, ring
        self._stamp = self._mtime()
        self._checked = time.monotonic()
        self._lock = threading.Lock()

    def _mtime(self) -> float | None:
        try:
            return self.file.stat().st_mtime_ns if self.file is not None else None
        except OSError:
            return None

    def current(self) -> KeyRing:
        if self.file is None or time.monotonic() - self._checked < RELOAD_S:
            return self.ring
        with self._lock:
            self._checked = time.monotonic()
            stamp = self._mtime()
            if stamp != self._stamp:
                self._stamp = stamp
                try:
                    ring = KeyRing.parse(self.text, self.file)
                except (OSError, ValueError) as e:
                    log.error("API key file %s not reloaded: %s", self.file, e)
                else:
                    if ring or not self.ring:  # never open a keyed API by emptying the file
                        self.ring = ring
                        log.info("API keys reloaded: %d key(s)", len(ring.entries))
                    else:
                        log.error("API key file %s is now empty: kept the old keys", self.file)
        return self.ring


class APIKeyMiddleware:
    """Pure ASGI (streamed uploads stay streamed): 401 problem+json without a valid key."""

    def __init__(self, app: ASGIApp, ring: KeyRing | RingSource) -> None:
        self.app = app
        self.source = ring if isinstance(ring, RingSource) else RingSource(None, None, ring)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        ring = self.source.current()
        if not ring:  # open API: one implicit tenant, the caller is its admin
            caller = Caller(_address(scope), DEFAULT_TENANT, Role.ADMIN)
            scope.setdefault("state", {})[CALLER] = caller
            await self.app(scope, receive, send)
            return
        if scope["path"] in OPEN_PATHS or scope["path"].startswith(OPEN_PREFIX):
            await self.app(scope, receive, send)
            return
        key: str | None = None
        for k, v in scope.get("headers", ()):
            if k == HEADER.encode():
                key = v.decode("latin-1")
                break
        entry = ring.lookup(key)
        if entry is None and VIEW_PATH.fullmatch(scope["path"]):
            scope.setdefault("state", {})[UNAUTHENTICATED_VIEW] = True
            await self.app(scope, receive, send)
            return
        if entry is None:
            from .errors import problem

            detail = (
                "Send a valid API key in the X-API-Key header."
                if key is None
                else "The API key is not valid."
            )
            resp = problem(401, detail, slug="unauthorized", headers={"WWW-Authenticate": "ApiKey"})
            await resp(scope, receive, send)
            return
        scope.setdefault("state", {})[CALLER] = Caller(entry.name, entry.tenant, entry.role)
        await self.app(scope, receive, send)


def load_ring(api_keys: str | None, api_keys_file: Path | None, *, require: bool) -> KeyRing:
    """The key ring from settings; refuses an empty one when keys are required."""
    ring = KeyRing.parse(api_keys, api_keys_file)
    if not ring:
        if require:
            raise RuntimeError(
                "REQUIRE_API_KEYS is true but no API keys are configured "
                "(set API_KEYS or API_KEYS_FILE; `python -m service.auth new <name>`)"
            )
        log.warning(
            "NO API KEYS CONFIGURED: the API is OPEN to anyone who can reach it "
            "(fine for local use; set API_KEYS and REQUIRE_API_KEYS=true to deploy)"
        )
    else:
        log.info(
            "API keys required: %d key(s): %s",
            len(ring.entries),
            ", ".join(f"{e.name} ({e.tenant}/{e.role.value})" for e in ring.entries),
        )
    return ring


def load_source(api_keys: str | None, api_keys_file: Path | None, *, require: bool) -> RingSource:
    return RingSource(api_keys, api_keys_file, load_ring(api_keys, api_keys_file, require=require))


# -- python -m service.auth: the key file's tool -------------------------------------
def _new(name: str, tenant: str = DEFAULT_TENANT, role: Role = Role.STATION) -> tuple[str, str]:
    key = "hks_" + secrets.token_urlsafe(32)
    return key, KeyEntry(name, bytes.fromhex(hash_key(key)), tenant, role).line()


def _write_file(path: Path, lines: list[str]) -> None:
    """Replace the key file in one rename, readable by its owner only (0600)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write("".join(ln + "\n" for ln in lines))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def main(argv: Iterable[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m service.auth", description="API keys, their tenants and roles."
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    new = sub.add_parser("new", help="make a key (printed once) and its entry")
    new.add_argument("name", help="the key's name (a station, a person)")
    new.add_argument("--tenant", default=DEFAULT_TENANT, help="its tenant (a factory)")
    new.add_argument("--role", default=Role.STATION.value, choices=[r.value for r in Role])
    new.add_argument("--file", type=Path, help="append the entry to this API_KEYS_FILE")
    ls = sub.add_parser("list", help="names, tenants and roles of a key file")
    ls.add_argument("--file", type=Path, required=True)
    rv = sub.add_parser("revoke", help="remove a key from a key file (the API reloads it)")
    rv.add_argument("name")
    rv.add_argument("--file", type=Path, required=True)
    args = ap.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.cmd == "new":
        if not _NAME.fullmatch(args.name) or not _TENANT.fullmatch(args.tenant):
            print("names: letters, digits, _ . @ - (1 to 64); tenants: no @", file=sys.stderr)
            return 2
        lines = args.file.read_text().splitlines() if args.file and args.file.exists() else []
        ring = KeyRing.parse("\n".join(lines))
        if any(e.name == args.name for e in ring.entries):
            print(f"a key named {args.name!r} exists already", file=sys.stderr)
            return 1
        key, entry = _new(args.name, args.tenant, Role(args.role))
        print(f"key (give to the station, shown once): {key}")
        if args.file:
            _write_file(args.file, [*lines, entry])
            print(f"added to {args.file}:                  {entry}")
        else:
            print(f"API_KEYS entry (server side):          {entry}")
        return 0
    lines = args.file.read_text().splitlines() if args.file.exists() else []
    ring = KeyRing.parse("\n".join(lines))
    if args.cmd == "list":
        for e in ring.entries:
            print(f"{e.name}\ttenant={e.tenant}\trole={e.role.value}")
        return 0
    kept = [ln for ln in lines if ln.split("#", 1)[0].strip().split(":", 1)[0].strip() != args.name]
    if len(kept) == len(lines):
        print(f"no key named {args.name!r} in {args.file}", file=sys.stderr)
        return 1
    _write_file(args.file, kept)
    print(f"revoked {args.name!r}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
