"""Per-station API keys (``X-API-Key``), stored hashed, compared in constant time.

Keys are random (``python -m service.auth new <name>`` makes one: 32 bytes from
``secrets``, 256 bits of entropy) and the server stores only their SHA-256.  A
slow password hash (scrypt, argon2) protects *low*-entropy secrets against
guessing; against a 256-bit random key a single SHA-256 is already out of reach
of any search, and it costs microseconds per request where scrypt would cost
tens of milliseconds of CPU on every call: on a small box that is a
denial-of-service lever for anyone who can send requests with made-up keys.

Configuration (settings): ``API_KEYS`` = ``name:sha256hex`` pairs separated by
commas or newlines, and/or ``API_KEYS_FILE`` (one pair a line, ``#`` comments).
``REQUIRE_API_KEYS=true`` (set in docker-compose.yml) makes ``create_app``
refuse to start without keys; otherwise no keys means an *open* API, which is
said loudly in the log (``make run`` for local use).

The presented key is hashed, and its digest compared with *every* stored digest
by ``hmac.compare_digest`` (no early exit), so timing says nothing about which
or how many bytes matched.  Keys are never logged: only the key's name is, and
the name is what per-client limits count by (``client_id``); with an open API
the client is its remote address.

Open paths (no key): liveness/readiness (probes), metrics (the scraper) and the
API documentation.  Everything under ``/v1`` needs a key.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import re
import secrets
import sys
from collections.abc import Iterable
from dataclasses import dataclass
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
_HEX = re.compile(r"[0-9a-f]{64}")
#: keys longer than this are not ours; refused before hashing
MAX_KEY_CHARS = 256


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class KeyRing:
    """Names and SHA-256 digests of the accepted keys."""

    entries: tuple[tuple[str, bytes], ...]

    @classmethod
    def parse(cls, text: str | None, file: Path | None = None) -> KeyRing:
        lines: list[str] = []
        if text:
            lines += re.split(r"[,\n]", text)
        if file is not None:
            lines += file.read_text().splitlines()
        entries: list[tuple[str, bytes]] = []
        for i, raw in enumerate(lines):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            name, sep, digest = line.partition(":")
            name, digest = name.strip(), digest.strip().lower()
            # the error names the entry by position only: a pasted raw key must
            # not end up in a log
            if not sep or not _NAME.fullmatch(name):
                raise ValueError(f"API key entry {i + 1}: expected name:sha256hex")
            if not _HEX.fullmatch(digest):
                raise ValueError(
                    f"API key entry {i + 1} ({name}): the hash must be 64 hex digits "
                    "(the SHA-256 of the key; see `python -m service.auth new`)"
                )
            entries.append((name, bytes.fromhex(digest)))
        names = [n for n, _ in entries]
        if len(set(names)) != len(names):
            raise ValueError("API key names must be unique")
        return cls(tuple(entries))

    def __bool__(self) -> bool:
        return bool(self.entries)

    def identify(self, key: str | None) -> str | None:
        """Name of the key, or None; constant time in which entry matches."""
        if not key or len(key) > MAX_KEY_CHARS:
            return None
        digest = hashlib.sha256(key.encode("utf-8", "replace")).digest()
        found: str | None = None
        for name, stored in self.entries:
            if hmac.compare_digest(digest, stored):
                found = name
        return found


def client_id(scope: Scope) -> str:
    """Who sent the request: the key's name, or ``addr:<ip>`` on an open API."""
    state = scope.get("state") or {}
    name = state.get("api_client")
    if name:
        return str(name)
    client = scope.get("client")
    return f"addr:{client[0]}" if client else "addr:unknown"


class APIKeyMiddleware:
    """Pure ASGI (streamed uploads stay streamed): 401 problem+json without a valid key."""

    def __init__(self, app: ASGIApp, ring: KeyRing) -> None:
        self.app = app
        self.ring = ring

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (
            scope["type"] != "http"
            or not self.ring
            or scope["path"] in OPEN_PATHS
            or scope["path"].startswith(OPEN_PREFIX)
        ):
            await self.app(scope, receive, send)
            return
        key: str | None = None
        for k, v in scope.get("headers", ()):
            if k == HEADER.encode():
                key = v.decode("latin-1")
                break
        name = self.ring.identify(key)
        if name is None and VIEW_PATH.fullmatch(scope["path"]):
            scope.setdefault("state", {})[UNAUTHENTICATED_VIEW] = True
            await self.app(scope, receive, send)
            return
        if name is None:
            from .errors import problem

            detail = (
                "Send a valid API key in the X-API-Key header."
                if key is None
                else "The API key is not valid."
            )
            resp = problem(401, detail, slug="unauthorized", headers={"WWW-Authenticate": "ApiKey"})
            await resp(scope, receive, send)
            return
        scope.setdefault("state", {})["api_client"] = name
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
            "API keys required: %d station key(s): %s",
            len(ring.entries),
            ", ".join(n for n, _ in ring.entries),
        )
    return ring


def _new(name: str) -> tuple[str, str]:
    key = "hks_" + secrets.token_urlsafe(32)
    return key, f"{name}:{hash_key(key)}"


def main(argv: Iterable[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 2 or args[0] != "new" or not _NAME.fullmatch(args[1]):
        print("usage: python -m service.auth new <station-name>", file=sys.stderr)
        return 2
    key, entry = _new(args[1])
    print(f"key (give to the station, shown once): {key}")
    print(f"API_KEYS entry (server side):          {entry}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
