"""A file being read: the seekable source, declared-count checks and
the byte and line helpers every reader shares."""

from __future__ import annotations

import io
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from typing import IO, BinaryIO

import numpy as np

from ..errors import InvalidCloudError

# bytes read for sniffing; also how far a text header row / count line is looked for
_HEAD_BYTES = 64 * 1024
# a PLY/PCD header longer than this is not a header (protects against endless comments)
_MAX_HEADER_BYTES = 16 * 1024 * 1024


@dataclass
class LoadedPoints:
    """Raw points as read (file order, uncleaned), the format, the reader's warnings.

    For a mesh (STL, OBJ, OFF, a PLY with faces) ``points`` are its vertices (for
    STL every triangle's corners, not yet welded) and ``faces`` its triangles.
    """

    points: np.ndarray
    format: str
    warnings: list[str]
    faces: np.ndarray | None = None


class _Source:
    """A seekable binary stream with its size and (maybe) its path."""

    def __init__(self, path_or_file: str | os.PathLike[str] | BinaryIO) -> None:
        self._own = False
        self.path: str | None = None
        if isinstance(path_or_file, str | os.PathLike):
            self.path = os.fspath(path_or_file)
            try:
                self.f: IO[bytes] = open(self.path, "rb")  # noqa: SIM115 - closed in close()
            except IsADirectoryError as exc:
                raise InvalidCloudError(f"{self.path} is a directory, not a file") from exc
            self._own = True
            self.name: str | None = self.path
        else:
            f = path_or_file
            if not (hasattr(f, "seekable") and f.seekable()):
                f = io.BytesIO(f.read())
            self.f = f
            self.name = getattr(path_or_file, "name", None)
            if not isinstance(self.name, str):
                self.name = None
        self.f.seek(0, os.SEEK_END)
        self.size = self.f.tell()
        self.f.seek(0)

    def read_at(self, offset: int, n: int = -1) -> bytes:
        self.f.seek(offset)
        data = self.f.read(n) if n >= 0 else self.f.read()
        if isinstance(data, str):
            raise InvalidCloudError("the file was opened in text mode; open it in binary mode")
        return data

    def close(self) -> None:
        if self._own:
            self.f.close()


def _check_declared(n: int, max_points: int | None) -> None:
    if max_points is not None and n > max_points:
        raise InvalidCloudError(
            f"the file declares {n} points; the limit is {max_points}",
            n_points=n,
            max_points=max_points,
        )


#: a count no file can hold: what a count of more digits than int64 reads as
_IMPOSSIBLE_COUNT = 10**18


def _is_count(token: str) -> bool:
    """An ASCII decimal count (``str.isdigit`` also takes '²' and other digits)."""
    return token.isascii() and token.isdigit()


def _count_of(token: str) -> int:
    """The value of a count token (``_is_count``); a count of more than 18 digits is
    ``_IMPOSSIBLE_COUNT`` (``int()`` refuses strings over 4300 digits, and no file has
    10^18 points), so every bound check refuses it with the same sentence."""
    return _IMPOSSIBLE_COUNT if len(token) > 18 else int(token)


def _truncated(n: int, what: str, row_bytes: int, available: int) -> InvalidCloudError:
    return InvalidCloudError(
        f"truncated: header declares {n} {what} of {row_bytes} bytes, file has only "
        f"{available} bytes of data",
        declared=n,
        row_bytes=row_bytes,
        available=available,
    )


def _read_header(
    src: _Source, terminator: re.Pattern[bytes], what: str, end_line: str
) -> tuple[bytes, re.Match[bytes]]:
    """Read the header up to the first match of ``terminator`` (its last line).

    Returns the bytes read and the match; the body starts at ``match.end()``.
    ``terminator`` must accept end-of-data instead of a newline (``\\Z``), which
    only counts when the whole file has been read (a header-only file).
    """
    chunk = _HEAD_BYTES
    while True:
        data = src.read_at(0, chunk)
        at_eof = len(data) < chunk
        m = terminator.search(data)
        if m and (at_eof or m.end() < len(data)):
            return data, m
        if at_eof:
            raise InvalidCloudError(f"the {what} header is not terminated (no '{end_line}' line)")
        if chunk >= _MAX_HEADER_BYTES:
            raise InvalidCloudError(
                f"the {what} header is longer than "
                f"{_MAX_HEADER_BYTES // (1024 * 1024)} MiB without an "
                f"'{end_line}' line"
            )
        chunk *= 4


def _xyz_from_records(rec: np.ndarray) -> np.ndarray:
    out = np.empty((rec.shape[0], 3), dtype=np.float64)
    for j, c in enumerate("xyz"):
        out[:, j] = rec[c]  # converts byte order and type in one pass
    return out


def _split(line: str, delimiter: str | None) -> list[str]:
    if delimiter is None:
        return line.split()
    tokens = [t.strip() for t in line.split(delimiter)]
    return [] if tokens == [""] else tokens


def _content_lines(text: str) -> Iterator[tuple[int, str]]:
    """(1-based line number, line) of non-blank, non-comment lines, lazily."""
    for lineno, line in enumerate(io.StringIO(text), start=1):
        body = line.split("#", 1)[0]
        if body.strip():
            yield lineno, body.rstrip("\r\n")


# --------------------------------------------------------------------------- helpers


def _is_binary(head: bytes) -> bool:
    """True for bytes no text point cloud would contain (NUL, or many control characters)."""
    sample = head[:8192]
    if not sample:
        return False
    if b"\x00" in sample:
        return True
    control = sum(1 for b in sample if b < 32 and b not in (9, 10, 12, 13)) + sample.count(127)
    return control > 0.01 * len(sample)


def _preview(head: bytes) -> str:
    sample = head[:16]
    if not _is_binary(sample) and sample.isascii():
        return repr(sample.decode("ascii"))
    return "bytes " + sample.hex(" ")


def _first_content_line(text: str) -> str:
    return next((line for _, line in _content_lines(text)), "")


def _decode(data: bytes) -> str:
    text = data.decode("utf-8", errors="replace")
    return text[1:] if text.startswith("\ufeff") else text
