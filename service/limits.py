"""Bounds of one request, enforced before a handler sees it.

* **Request line and headers** (the HTTP server): uvicorn's httptools parser
  keeps a URL and headers of any length; :class:`BoundedHttpToolsProtocol`
  answers 414 past ``MAX_URL_BYTES`` of URL and 431 past ``MAX_HEADER_BYTES``
  of headers while they arrive, so a giant request line costs no memory.
  ``python -m service.serve`` runs uvicorn with it (``service.run.api_command``).
* **URL** (the app, whatever server runs it): a path + query over
  ``MAX_URL_BYTES`` is 414 (:class:`RequestLimitsMiddleware`).
* **Bodies other than uploads** (``PATCH /v1/clouds/{id}``, ``POST
  /v1/similarity``, ...): at most ``MAX_JSON_BODY_BYTES``, refused with 413 from
  ``Content-Length`` before reading, or while reading; a JSON body nested
  deeper than ``MAX_JSON_DEPTH`` is 422 (Python's parser would hit its
  recursion limit, a 500).  Uploads (``POST /v1/clouds``) stream through
  ``service.upload``, which bounds their size, parts and fields itself.
* **Text**: :func:`check_text` refuses control characters in names and labels
  (422), so that they never reach another station's terminal.
"""

from __future__ import annotations

import json
import unicodedata
from http import HTTPStatus
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .errors import (
    TYPE_PREFIX,
    InvalidInput,
    PayloadTooLarge,
    ServiceError,
    UriTooLong,
    problem_response,
)

#: hard bounds of the HTTP server itself (the app's MAX_URL_BYTES is checked too)
SERVER_MAX_URL_BYTES = 16 * 1024
MAX_HEADER_BYTES = 64 * 1024
#: nesting of a JSON form field of an upload (labels: 1, params: 2)
MAX_FIELD_DEPTH = 8
#: the route whose body is a streamed multipart upload (bounded by service.upload)
UPLOAD_ROUTE = ("POST", "/v1/clouds")


class JsonBodyTooLarge(PayloadTooLarge):
    def __init__(self, limit: int) -> None:
        super().__init__(limit)
        self.detail = f"The request body exceeds the limit of {limit} bytes."


def json_depth(data: bytes | str) -> int:
    """Deepest nesting of ``[``/``{`` in a JSON text (strings skipped), without parsing it."""
    text = data.decode("utf-8", "replace") if isinstance(data, bytes) else data
    depth = deepest = 0
    in_str = escaped = False
    for ch in text:
        if in_str:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def check_json_depth(data: bytes | str, limit: int, what: str) -> None:
    d = json_depth(data)
    if d > limit:
        raise InvalidInput(
            f"{what} is nested {d} levels deep; at most {limit} are accepted.",
            depth=d,
            max_depth=limit,
        )


def has_control(text: str) -> bool:
    """True when ``text`` holds a control or format character (C0, DEL, C1, bidi ...)."""
    return any(unicodedata.category(ch) in ("Cc", "Cf") for ch in text)


def check_text(value: str, what: str) -> str:
    """``value``, or 422 if it holds control characters (terminal escapes, newlines)."""
    if has_control(value):
        raise InvalidInput(f"{what} must not contain control characters.")
    return value


def strip_control(value: str) -> str:
    """``value`` with control characters replaced by U+FFFD (for names taken from
    file names, which the client did not type as a name)."""
    return "".join("\ufffd" if unicodedata.category(ch) in ("Cc", "Cf") else ch for ch in value)


class RequestLimitsMiddleware:
    """414 for a long URL; bounded, depth-checked JSON bodies (see the module docstring)."""

    def __init__(self, app: ASGIApp, *, max_url: int, max_body: int, max_depth: int) -> None:
        self.app = app
        self.max_url = max_url
        self.max_body = max_body
        self.max_depth = max_depth

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        read: dict[str, bool] = {"done": scope["method"] not in ("POST", "PUT", "PATCH")}
        try:
            url_len = len(scope.get("raw_path") or scope["path"].encode()) + len(
                scope.get("query_string", b"")
            )
            if url_len > self.max_url:
                raise UriTooLong(url_len, self.max_url)
            streamed = scope["method"] not in ("POST", "PUT", "PATCH") or (
                (scope["method"], scope["path"].rstrip("/")) == UPLOAD_ROUTE
            )
            body = None if streamed else await self._read_body(scope, receive, read)
        except ServiceError as exc:
            await _drain_and_answer(exc, scope, receive, send, body_read=read["done"])
            return
        await self.app(scope, receive if body is None else _replay(body, receive), send)

    async def _read_body(self, scope: Scope, receive: Receive, read: dict[str, bool]) -> bytes:
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length", b"")
        if declared.isdigit() and int(declared) > self.max_body:
            raise JsonBodyTooLarge(self.max_body)
        chunks: list[bytes] = []
        size = 0
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                read["done"] = True
                break
            if not msg.get("more_body", False):
                read["done"] = True
            chunk = msg.get("body", b"")
            size += len(chunk)
            if size > self.max_body:
                raise JsonBodyTooLarge(self.max_body)
            chunks.append(chunk)
            if not msg.get("more_body", False):
                break
        body = b"".join(chunks)
        ctype = headers.get(b"content-type", b"").split(b";")[0].strip().lower()
        if ctype == b"application/json" or ctype.endswith(b"+json"):
            check_json_depth(body, self.max_depth, "The JSON body")
        return body


def _replay(body: bytes, receive: Receive) -> Receive:
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()  # after the body: the disconnect, when it comes

    return replay


#: a refused body is read and dropped up to this much, so that the client (which
#: sends its whole body before it reads) gets the answer rather than a reset
DRAIN_BYTES = 32 * 2**20


async def _drain_and_answer(
    exc: ServiceError, scope: Scope, receive: Receive, send: Send, *, body_read: bool = True
) -> None:
    if not body_read and scope.get("method") in ("POST", "PUT", "PATCH"):
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length", b"")
        if not declared.isdigit() or int(declared) <= DRAIN_BYTES:
            drained = 0
            try:
                while drained <= DRAIN_BYTES:
                    msg = await receive()
                    if msg["type"] != "http.request":
                        break
                    drained += len(msg.get("body", b""))  # dropped: nothing is kept
                    if not msg.get("more_body", False):
                        break
            except ServiceError:
                pass  # stalled (408): answer what we have to say anyway
    response = problem_response(exc)
    # the connection is not reused after a refused body: the client may still be sending it
    response.headers["Connection"] = "close"
    await response(scope, receive, send)


def problem_json(status: int, detail: str, slug: str, **extensions: Any) -> bytes:
    """A problem+json body, for answers the HTTP server writes itself (no app)."""
    body = {
        "type": TYPE_PREFIX + slug,
        "title": HTTPStatus(status).phrase,
        "status": status,
        "detail": detail,
        **extensions,
    }
    return json.dumps(body).encode()
