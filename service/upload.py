"""Receiving an upload: multipart/form-data streamed straight into the artifact store.

Starlette's form parser would first spool the whole file to a temporary file
outside DATA_DIR and only then let us look at its size and format.  Here the
body is parsed as it arrives (python-multipart's streaming parser): the file
part goes to ``DATA_DIR/uploads/<random>.part`` in chunks as they come, its
first bytes decide the format (415 at once if we cannot read it), and the size
limit is enforced while counting (413 at once), so a bad upload costs neither
memory nor a full transfer.  The SHA-256 of the file is computed on the way,
for Idempotency-Key checks.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import Request

from .errors import InvalidInput, PayloadTooLarge, UnsupportedMediaType
from .formats import SNIFF_BYTES

#: text fields (name, params JSON) are small; anything larger is not one of ours
MAX_FIELD_BYTES = 64 * 1024
#: multipart framing and the text fields, on top of the file itself
ENVELOPE_BYTES = 256 * 1024
FILE_FIELD = "file"

Sniffer = Callable[[bytes, "str | None"], str]


@dataclass
class ReceivedUpload:
    path: Path
    size: int
    sha256: str
    format: str
    filename: str | None
    fields: dict[str, str] = field(default_factory=dict)

    def discard(self) -> None:
        self.path.unlink(missing_ok=True)


class _Receiver:
    """Callbacks of the streaming parser; raises ServiceErrors from inside them."""

    def __init__(self, dest: Path, max_bytes: int, sniff: Sniffer) -> None:
        self.dest = dest
        self.max_bytes = max_bytes
        self.sniff = sniff
        self.fields: dict[str, str] = {}
        self.file: BinaryIO | None = None
        self.got_file = False
        self.filename: str | None = None
        self.format: str | None = None
        self.size = 0
        self.hash = hashlib.sha256()
        self._head = bytearray()
        self._headers: dict[bytes, bytes] = {}
        self._hname = bytearray()
        self._hvalue = bytearray()
        self._part: str | None = None  # field name of the current part
        self._is_file = False
        self._text = bytearray()
        #: every part, as a person would name it (for the error when 'file' is missing)
        self.parts: list[str] = []
        self.part_names: list[str] = []
        self._foreign_file = False  # a file sent in a part not named 'file'

    # -- parser callbacks ---------------------------------------------------
    def on_part_begin(self) -> None:
        self._headers, self._part, self._is_file, self._text = {}, None, False, bytearray()
        self._foreign_file = False

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._hname += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._hvalue += data[start:end]

    def on_header_end(self) -> None:
        self._headers[bytes(self._hname).lower()] = bytes(self._hvalue)
        self._hname, self._hvalue = bytearray(), bytearray()

    def on_headers_finished(self) -> None:
        _, opts = parse_options_header(self._headers.get(b"content-disposition", b""))
        name = opts.get(b"name", b"").decode("utf-8", "replace")
        self._part = name
        raw_filename = opts.get(b"filename")
        shown = raw_filename.decode("utf-8", "replace") if raw_filename else None
        self.parts.append(f"{name!r} (a file, {shown!r})" if shown else repr(name))
        self.part_names.append(name)
        self._foreign_file = name != FILE_FIELD and raw_filename is not None
        if name == FILE_FIELD:
            if self.got_file:
                raise InvalidInput("Send exactly one 'file' part.")
            self.got_file = self._is_file = True
            raw = opts.get(b"filename")
            self.filename = os.path.basename(raw.decode("utf-8", "replace")) if raw else None
            self.file = open(self.dest, "wb")  # noqa: SIM115 (closed in on_part_end / close)

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        chunk = data[start:end]
        if self._foreign_file:
            return  # not ours: told in the missing-'file' error (the body limit still counts it)
        if not self._is_file:
            self._text += chunk
            if len(self._text) > MAX_FIELD_BYTES:
                hint = "" if self.got_file else " (the point cloud goes in a part named 'file')"
                raise InvalidInput(
                    f"Form field {self._part!r} is over {MAX_FIELD_BYTES} bytes{hint}."
                )
            return
        self.size += len(chunk)
        if self.size > self.max_bytes:
            raise PayloadTooLarge(self.max_bytes)
        if self.format is None:
            self._head += chunk
            if len(self._head) >= SNIFF_BYTES:
                self._decide_format()
        self.hash.update(chunk)
        assert self.file is not None
        self.file.write(chunk)

    def on_part_end(self) -> None:
        if self._is_file:
            if self.size == 0:
                raise InvalidInput("The uploaded file is empty.")
            if self.format is None:
                self._decide_format()
            assert self.file is not None
            self.file.close()
            self.file = None
        elif self._part and not self._foreign_file:
            try:
                self.fields[self._part] = self._text.decode("utf-8")
            except UnicodeDecodeError:
                raise InvalidInput(f"Form field {self._part!r} is not UTF-8 text.") from None

    # -----------------------------------------------------------------------
    def _decide_format(self) -> None:
        self.format = self.sniff(bytes(self._head[:SNIFF_BYTES]), self.filename)
        self._head = bytearray()

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None


def _feed(parser: MultipartParser, chunk: bytes | None) -> None:
    """Write a chunk to the parser (None: the end); a body that is not multipart as
    it says is the client's error, not ours."""
    try:
        if chunk is None:
            parser.finalize()
        else:
            parser.write(chunk)
    except MultipartParseError as e:
        raise InvalidInput(f"The multipart body is malformed: {e}.", loc=["body"]) from None


async def receive_upload(
    request: Request, dest: Path, *, max_bytes: int, sniff: Sniffer
) -> ReceivedUpload:
    """Parse the multipart body of ``request``, writing its ``file`` part to ``dest``."""
    ctype, opts = parse_options_header(request.headers.get("content-type"))
    if ctype != b"multipart/form-data" or b"boundary" not in opts:
        raise UnsupportedMediaType("Send the cloud as multipart/form-data with a 'file' part.")
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > max_bytes + ENVELOPE_BYTES:
        raise PayloadTooLarge(max_bytes)  # refused before reading a byte of it

    rx = _Receiver(dest, max_bytes, sniff)
    parser = MultipartParser(
        opts[b"boundary"],
        {
            "on_part_begin": rx.on_part_begin,
            "on_part_data": rx.on_part_data,
            "on_part_end": rx.on_part_end,
            "on_header_field": rx.on_header_field,
            "on_header_value": rx.on_header_value,
            "on_header_end": rx.on_header_end,
            "on_headers_finished": rx.on_headers_finished,
        },
    )
    received = 0
    try:
        async for chunk in request.stream():
            received += len(chunk)
            if received > max_bytes + ENVELOPE_BYTES:
                raise PayloadTooLarge(max_bytes)
            # writes of one chunk (<= 64 KiB) go to the page cache in microseconds:
            # not worth a thread hop per chunk
            _feed(parser, chunk)
        _feed(parser, None)
        if not rx.got_file:
            parts = ", ".join(rx.parts) if rx.parts else "none"
            raise InvalidInput(
                "The multipart body has no 'file' part: the point cloud goes in a part named "
                f"'file' (curl -F file=@part.ply). Parts received: {parts}.",
                parts_received=rx.part_names,
            )
        if rx.file is not None:
            raise InvalidInput("The multipart body ended inside the 'file' part.")
    except BaseException:
        rx.close()
        dest.unlink(missing_ok=True)
        raise
    assert rx.format is not None
    return ReceivedUpload(
        path=dest,
        size=rx.size,
        sha256=rx.hash.hexdigest(),
        format=rx.format,
        filename=rx.filename,
        fields=rx.fields,
    )
