"""Text formats: XYZ, PTS (with count lines, one scan or several), CSV and TXT."""

from __future__ import annotations

import io
import re
import warnings
from collections import Counter
from collections.abc import Iterator

import numpy as np

from ..errors import InvalidCloudError, UnsupportedFormatError
from .source import (
    _HEAD_BYTES,
    _check_declared,
    _content_lines,
    _count_of,
    _decode,
    _is_binary,
    _is_count,
    _preview,
    _Source,
    _split,
)

_NUMBER = re.compile(
    r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|[+-]?(nan|inf|infinity)", re.IGNORECASE
)


def _read_text(src: _Source, fmt: str, max_points: int | None, warn: list[str]) -> np.ndarray:
    if max_points is not None:
        # before reading the file whole: far over the limit is refused from its lines
        n = _count_rows_of(src)
        if n > max_points + TEXT_SLACK_LINES:
            raise InvalidCloudError(
                f"the file has {n} points; the limit is {max_points}",
                n_points=n,
                max_points=max_points,
            )
    data = src.read_at(0)
    if _is_binary(data[:_HEAD_BYTES]):
        raise UnsupportedFormatError(
            f"the file is named as {fmt.upper()} text but contains "
            f"binary data (it starts with {_preview(data)})"
        )
    text = _decode(data)
    lines = _content_lines(text)
    first = next(lines, None)
    if first is None:
        return np.empty((0, 3))
    lineno, line = first
    delimiter = "," if "," in line else (";" if ";" in line else None)
    tokens = _split(line, delimiter)
    skiprows = 0
    cols: tuple[int, ...] = (0, 1, 2)
    declared: int | None = None
    if len(tokens) == 1 and _is_count(tokens[0]):
        # Leica PTS count line (also accepted in other text formats)
        declared = _count_of(tokens[0])
        _check_declared(declared, max_points)
        skiprows = lineno
        nxt = next(lines, None)
        if nxt is None:
            return np.empty((0, 3))
        line = nxt[1]
        delimiter = "," if "," in line else (";" if ";" in line else None)
    elif not all(_NUMBER.fullmatch(t) for t in tokens[:3]) or len(tokens) < 3:
        if all(_NUMBER.fullmatch(t) for t in tokens):
            raise InvalidCloudError(
                f"line {lineno}: expected at least 3 numbers (x y z), got "
                f"{len(tokens)}: {line.strip()[:80]!r}",
                line=lineno,
            )
        # a header row: use its x/y/z names if it has them, else the first 3 columns
        names = [t.strip().strip("\"'").lstrip("/#").strip().lower() for t in tokens]
        if all(c in names for c in "xyz"):
            cols = tuple(names.index(c) for c in "xyz")
        skiprows = lineno
    min_tokens = max(cols) + 1
    try:
        pts = _loadtxt(
            text,
            delimiter=delimiter,
            skiprows=skiprows,
            usecols=cols,
            # one row past the limit is enough to refuse: never parse the rest
            max_rows=None if max_points is None else max_points + 1,
            first_lineno=1,
            comments="#",
            min_tokens=min_tokens,
        )
    except InvalidCloudError:
        if fmt != "pts" and declared is None:
            raise
        # multi-scan PTS: several blocks, each with its own count line
        pts, declared = _read_pts_blocks(text, delimiter, cols, skiprows, max_points)
    if max_points is not None and pts.shape[0] > max_points:
        # the parse stopped one row past the limit; the count is of the file's lines
        # that are neither blank nor comments (memchr-fast, nothing allocated per row)
        n = max(_count_rows_of(src), max_points + 1)
        raise InvalidCloudError(
            f"the file has {n} points; the limit is {max_points}",
            n_points=n,
            max_points=max_points,
        )
    if declared is not None and declared != pts.shape[0]:
        warn.append(f"the count line declares {declared} points but the file has {pts.shape[0]}")
    return pts


class TextRowCounter:
    """Rows of a text file fed in chunks: line ends, less the blank lines and those
    that start with ``#`` (memchr-fast ``bytes.count``; nothing allocated per row).

    An upper bound on the points a text file holds, give or take a header row, PTS
    count lines and indented comments; the API counts an upload with it while the
    file streams, and the reader before it parses (see ``TEXT_SLACK_LINES``)."""

    def __init__(self) -> None:
        self.rows = 0
        self._last = b"\n"  # the bytes before the next chunk (a file starts a line)
        self._open_line = False

    def feed(self, chunk: bytes) -> int:
        if not chunk:
            return self.rows
        # a line start just before this chunk: the last byte (last two for "\r\n")
        seam1, seam2 = self._last[-1:] + chunk, self._last + chunk
        self.rows += (
            chunk.count(b"\n") - seam1.count(b"\n#") - seam1.count(b"\n\n") - seam2.count(b"\n\r\n")
        )
        self._last = seam2[-2:]
        self._open_line = not chunk.endswith(b"\n")
        return self.rows

    @property
    def total(self) -> int:
        """Rows, the last one counted even without its line end."""
        return self.rows + (1 if self._open_line and self._last[-1:] not in b"\r\n" else 0)


#: lines of a text file that may be no point (a header row, PTS count lines, ...):
#: a file is refused from its line count only this far over the limit
TEXT_SLACK_LINES = 1000


def _count_rows_of(src: _Source) -> int:
    counter = TextRowCounter()
    src.f.seek(0)
    while chunk := src.f.read(1 << 20):
        counter.feed(chunk)
    return counter.total


def _loadtxt(
    text: str,
    *,
    delimiter: str | None,
    skiprows: int,
    usecols: tuple[int, ...],
    max_rows: int | None,
    first_lineno: int,
    comments: str | None,
    min_tokens: int,
) -> np.ndarray:
    """np.loadtxt fast path; on failure, find and name the bad line."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
            pts = np.loadtxt(
                io.StringIO(text),
                dtype=np.float64,
                delimiter=delimiter,
                skiprows=skiprows,
                usecols=usecols,
                max_rows=max_rows,
                comments=comments,
                ndmin=2,
            )
    except ValueError as exc:
        where = _find_bad_line(text, delimiter, skiprows, usecols, max_rows, comments, min_tokens)
        if where is None:
            raise InvalidCloudError(f"the file's numbers could not be read: {exc}") from exc
        lineno, why = where
        raise InvalidCloudError(
            f"line {lineno + first_lineno - 1}: {why}", line=lineno + first_lineno - 1
        ) from exc
    return pts.reshape(-1, 3)


def _find_bad_line(
    text: str,
    delimiter: str | None,
    skiprows: int,
    usecols: tuple[int, ...],
    max_rows: int | None,
    comments: str | None,
    min_tokens: int,
) -> tuple[int, str] | None:
    """(1-based line in ``text``, reason) of the first line np.loadtxt would refuse."""
    rows = 0
    for lineno, line in enumerate(io.StringIO(text), start=1):
        if lineno <= skiprows:
            continue
        body = line.split(comments, 1)[0] if comments else line
        tokens = _split(body, delimiter)
        if not tokens:
            continue
        shown = line.strip()[:80]
        if len(tokens) < min_tokens:
            return lineno, (f"expected at least {min_tokens} values, got {len(tokens)}: {shown!r}")
        for c in usecols:
            if not _NUMBER.fullmatch(tokens[c]):
                return lineno, f"{tokens[c][:40]!r} is not a number (in {shown!r})"
        rows += 1
        if max_rows is not None and rows >= max_rows:
            break
    return None


def _read_pts_blocks(
    text: str,
    delimiter: str | None,
    cols: tuple[int, ...],
    skiprows: int,
    max_points: int | None = None,
) -> tuple[np.ndarray, int]:
    """Points of a text file whose blocks each start with a count line; (points, sum of counts)."""
    counts: list[int] = []

    def data_lines() -> Iterator[str]:
        for lineno, line in enumerate(io.StringIO(text), start=1):
            s = line.strip()
            if _is_count(s):
                counts.append(_count_of(s))
            elif lineno > skiprows:
                yield line

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            pts = np.loadtxt(
                data_lines(),
                dtype=np.float64,
                delimiter=delimiter,
                usecols=cols,
                comments="#",
                ndmin=2,
                max_rows=None if max_points is None else max_points + 1,
            )
    except ValueError as exc:
        _parse_text_slow(text, delimiter, cols, skiprows)  # raises naming the line
        raise InvalidCloudError(f"the file's numbers could not be read: {exc}") from exc
    return pts.reshape(-1, 3), sum(counts)


def _parse_text_slow(
    text: str, delimiter: str | None, cols: tuple[int, ...], skiprows: int
) -> tuple[np.ndarray, int]:
    """Line-by-line parse that skips count lines; returns (points, sum of counts).

    Slow; used to name the bad line when the fast path fails.  The first
    ``skiprows`` lines (a header row) are not parsed, but count lines among
    them are counted.
    """
    out: list[tuple[float, float, float]] = []
    declared = 0
    need = max(cols) + 1
    for lineno, line in enumerate(io.StringIO(text), start=1):
        tokens = _split(line.split("#", 1)[0], delimiter)
        is_count = len(tokens) == 1 and _is_count(tokens[0])
        if lineno <= skiprows:
            declared += _count_of(tokens[0]) if is_count else 0
            continue
        if not tokens:
            continue
        if is_count:
            declared += _count_of(tokens[0])
            continue
        if len(tokens) < need:
            raise InvalidCloudError(
                f"line {lineno}: expected at least {need} values, got "
                f"{len(tokens)}: {line.strip()[:80]!r}",
                line=lineno,
            )
        try:
            out.append((float(tokens[cols[0]]), float(tokens[cols[1]]), float(tokens[cols[2]])))
        except ValueError:
            bad = next(
                (tokens[c] for c in cols if not _NUMBER.fullmatch(tokens[c])), tokens[cols[0]]
            )
            raise InvalidCloudError(
                f"line {lineno}: {bad[:40]!r} is not a number (in {line.strip()[:80]!r})",
                line=lineno,
            ) from None
    return np.array(out, dtype=np.float64).reshape(-1, 3), declared


def check_text_table(head: bytes) -> None:
    """Refuse text that is not a table of points, from its first bytes.

    A text cloud has one point a line, x y z first: at least one row of >= 3
    numbers, and its rows of numbers mostly of one width >= 3.  (A row of
    another width among them is left to the reader, which names its line.)
    Count lines (one integer, PTS) and header rows are not rows of numbers.
    """
    text = _decode(head)
    lines = [line for _, line in _content_lines(text)]
    if len(lines) > 1 and not text.endswith(("\n", "\r")):
        lines.pop()  # cut by the end of the head
    widths: Counter[int] = Counter()
    for line in lines:
        delimiter = "," if "," in line else (";" if ";" in line else None)
        tokens = _split(line, delimiter)
        if len(tokens) == 1 and tokens[0].isdigit():
            continue
        if tokens and all(_NUMBER.fullmatch(t) for t in tokens):
            widths[len(tokens)] += 1
    if widths and max(widths) >= 3:
        # the commonest width; on a tie the widest
        width = max(widths, key=lambda w: (widths[w], w))
        if width >= 3:
            return
        reason = f"its rows hold {width} numbers, not 3 (x y z)"
    elif widths:
        reason = (
            f"its rows hold {max(widths)} number{'s' if max(widths) > 1 else ''}, not 3 (x y z)"
        )
    else:
        reason = "no line holds 3 numbers (x y z)"
    raise UnsupportedFormatError(
        f"the file is text but not a point cloud: {reason}; it starts with {_preview(head)}",
        detected="text",
        reason=reason,
    )
