"""Receiving an upload: multipart/form-data streamed straight into the artifact store.

Starlette's form parser would first spool the whole file to a temporary file
outside DATA_DIR and only then let us look at its size and format.  Here the
body is parsed as it arrives (python-multipart's streaming parser): the file
part goes to ``DATA_DIR/uploads/<random>.part`` in chunks as they come, its
first bytes decide the format (415 at once if we cannot read it), and the size
limit is enforced while counting (413 at once), so a bad upload costs neither
memory nor a full transfer.  The SHA-256 of the file is computed on the way,
for Idempotency-Key checks.

Everything besides the file is bounded too: at most ``MAX_PARTS`` parts, of
which only the text fields in ``TEXT_FIELDS`` are kept (others are counted
and dropped), each at most ``MAX_FIELD_BYTES``; at most ``MAX_PART_HEADERS``
headers of ``MAX_PART_HEADER_BYTES`` in all per part.  The file is fsynced
(off the event loop) before the upload is answered, so a 202 never points at
a file a power loss could truncate.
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
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request

from hks.io import TEXT_FORMATS, TEXT_SLACK_LINES, TextRowCounter

from .errors import InvalidInput, PayloadTooLarge, UnsupportedMediaType
from .formats import SNIFF_BYTES

#: text fields (name, params JSON) are small; anything larger is not one of ours
MAX_FIELD_BYTES = 64 * 1024
#: multipart framing and the text fields, on top of the file itself
ENVELOPE_BYTES = 256 * 1024
FILE_FIELD = "file"
#: the text fields an upload may carry (others are dropped unread)
TEXT_FIELDS = frozenset({"name", "params", "labels"})
#: parts of one multipart body: the file, the text fields and a little slack
MAX_PARTS = 8
MAX_PART_HEADERS = 16
MAX_PART_HEADER_BYTES = 8 * 1024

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

    def __init__(
        self, dest: Path, max_bytes: int, sniff: Sniffer, max_rows: int | None = None
    ) -> None:
        self.dest = dest
        self.max_bytes = max_bytes
        self.max_rows = max_rows
        self.rows = TextRowCounter()
        self.sniff = sniff
        self.fields: dict[str, str] = {}
        self.file: BinaryIO | None = None
        self.in_file = False  # inside the file part (begun, not ended)
        self.got_file = False
        self.parts = 0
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
        self._header_bytes = 0
        #: every part, as a person would name it (for the error when 'file' is missing)
        self.part_labels: list[str] = []
        self.part_names: list[str] = []
        self._foreign_file = False  # a file sent in a part not named 'file'

    # -- parser callbacks ---------------------------------------------------
    def on_part_begin(self) -> None:
        self.parts += 1
        if self.parts > MAX_PARTS:
            raise InvalidInput(
                f"The multipart body has more than {MAX_PARTS} parts; an upload has a "
                f"'file' part and the text fields {', '.join(sorted(TEXT_FIELDS))}.",
                max_parts=MAX_PARTS,
            )
        self._headers, self._part, self._is_file, self._text = {}, None, False, bytearray()
        self._header_bytes = 0
        self._foreign_file = False

    def _count_header(self, n: int) -> None:
        self._header_bytes += n
        if self._header_bytes > MAX_PART_HEADER_BYTES:
            raise InvalidInput(
                f"A multipart part has over {MAX_PART_HEADER_BYTES} bytes of headers."
            )

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._count_header(end - start)
        self._hname += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._count_header(end - start)
        self._hvalue += data[start:end]

    def on_header_end(self) -> None:
        if len(self._headers) >= MAX_PART_HEADERS:
            raise InvalidInput(f"A multipart part has over {MAX_PART_HEADERS} headers.")
        self._headers[bytes(self._hname).lower()] = bytes(self._hvalue)
        self._hname, self._hvalue = bytearray(), bytearray()

    def on_headers_finished(self) -> None:
        _, opts = parse_options_header(self._headers.get(b"content-disposition", b""))
        name = opts.get(b"name", b"").decode("utf-8", "replace")
        self._part = name
        raw_filename = opts.get(b"filename")
        shown = raw_filename.decode("utf-8", "replace") if raw_filename else None
        self.part_labels.append(f"{name!r} (a file, {shown!r})" if shown else repr(name))
        self.part_names.append(name)
        self._foreign_file = name != FILE_FIELD and raw_filename is not None
        if name == FILE_FIELD:
            if self.got_file:
                raise InvalidInput("Send exactly one 'file' part.")
            self.got_file = self._is_file = self.in_file = True
            raw = opts.get(b"filename")
            self.filename = os.path.basename(raw.decode("utf-8", "replace")) if raw else None
            self.file = open(self.dest, "wb")  # noqa: SIM115 (closed in on_part_end / close)

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        chunk = data[start:end]
        if self._foreign_file:
            return  # not ours: told in the missing-'file' error (the body limit still counts it)
        if not self._is_file:
            if len(self._text) + len(chunk) > MAX_FIELD_BYTES:
                hint = "" if self.got_file else " (the point cloud goes in a part named 'file')"
                raise InvalidInput(
                    f"Form field {self._part!r} is over {MAX_FIELD_BYTES} bytes{hint}."
                )
            if self._part in TEXT_FIELDS:
                self._text += chunk
            return
        self.size += len(chunk)
        if self.size > self.max_bytes:
            raise PayloadTooLarge(self.max_bytes)
        if self.format is None:
            self._head += chunk
            if len(self._head) >= SNIFF_BYTES:
                self._decide_format()
        if self.max_rows is not None:
            self._count_rows(chunk)
        self.hash.update(chunk)
        assert self.file is not None
        self.file.write(chunk)

    def on_part_end(self) -> None:
        if self._is_file:
            if self.size == 0:
                raise InvalidInput("The uploaded file is empty.")
            if self.format is None:
                self._decide_format()
            self.in_file = False  # closed (after an fsync) by receive_upload
        elif self._part in TEXT_FIELDS and not self._foreign_file:
            try:
                self.fields[self._part] = self._text.decode("utf-8")
            except UnicodeDecodeError:
                raise InvalidInput(f"Form field {self._part!r} is not UTF-8 text.") from None

    def _count_rows(self, chunk: bytes) -> None:
        """Count text rows while the file streams (memchr-speed ``bytes.count``), and
        refuse a text file with more lines than ``max_rows`` points (+ slack) at once,
        rather than after the worker has parsed all of it."""
        rows = self.rows.feed(chunk)
        assert self.max_rows is not None
        if self.format in TEXT_FORMATS and rows > self.max_rows + TEXT_SLACK_LINES:
            raise InvalidInput(
                f"The file has over {rows} point lines; this server accepts at "
                f"most {self.max_rows} points.",
                max_points=self.max_rows,
            )

    # -----------------------------------------------------------------------
    def _decide_format(self) -> None:
        self.format = self.sniff(bytes(self._head[:SNIFF_BYTES]), self.filename)
        self._head = bytearray()

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None

    def sync_and_close(self) -> None:
        """Flush the file to the disk (blocking: run it in a thread), then close it."""
        if self.file is not None:
            self.file.flush()
            os.fsync(self.file.fileno())
            self.close()


def _feed(parser: MultipartParser, chunk: bytes | None) -> None:
    """Write a chunk to the parser (None: the end); a body that is not multipart as it
    says (or beyond the parser's own bounds) is the client's error, not ours."""
    try:
        if chunk is None:
            parser.finalize()
        else:
            parser.write(chunk)
    except MultipartParseError as e:
        raise InvalidInput(f"The multipart body is malformed: {e}.", loc=["body"]) from None


async def receive_upload(
    request: Request, dest: Path, *, max_bytes: int, sniff: Sniffer, max_rows: int | None = None
) -> ReceivedUpload:
    """Parse the multipart body of ``request``, writing its ``file`` part to ``dest``."""
    ctype, opts = parse_options_header(request.headers.get("content-type"))
    if ctype != b"multipart/form-data" or b"boundary" not in opts:
        raise UnsupportedMediaType("Send the cloud as multipart/form-data with a 'file' part.")
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > max_bytes + ENVELOPE_BYTES:
        raise PayloadTooLarge(max_bytes)  # refused before reading a byte of it

    rx = _Receiver(dest, max_bytes, sniff, max_rows)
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
            parts = ", ".join(rx.part_labels) if rx.part_labels else "none"
            raise InvalidInput(
                "The multipart body has no 'file' part: the point cloud goes in a part named "
                f"'file' (curl -F file=@part.ply). Parts received: {parts}.",
                parts_received=rx.part_names,
            )
        if rx.in_file:
            raise InvalidInput("The multipart body ended inside the 'file' part.")
        await run_in_threadpool(rx.sync_and_close)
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
