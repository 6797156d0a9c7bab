"""Text formats: XYZ, PTS (with count lines, one scan or several), CSV and TXT."""

from __future__ import annotations

import io
import re
import warnings
from collections.abc import Iterator

import numpy as np

from ..errors import InvalidCloudError, UnsupportedFormatError
from .source import (
    _HEAD_BYTES,
    _check_declared,
    _content_lines,
    _decode,
    _is_binary,
    _preview,
    _Source,
    _split,
)

_NUMBER = re.compile(
    r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|[+-]?(nan|inf|infinity)", re.IGNORECASE
)


def _read_text(src: _Source, fmt: str, max_points: int | None, warn: list[str]) -> np.ndarray:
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
    if len(tokens) == 1 and tokens[0].isdigit():
        # Leica PTS count line (also accepted in other text formats)
        declared = int(tokens[0])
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
            max_rows=None,
            first_lineno=1,
            comments="#",
            min_tokens=min_tokens,
        )
    except InvalidCloudError:
        if fmt != "pts" and declared is None:
            raise
        # multi-scan PTS: several blocks, each with its own count line
        pts, declared = _read_pts_blocks(text, delimiter, cols, skiprows)
    if declared is not None and declared != pts.shape[0]:
        warn.append(f"the count line declares {declared} points but the file has {pts.shape[0]}")
    return pts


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
    text: str, delimiter: str | None, cols: tuple[int, ...], skiprows: int
) -> tuple[np.ndarray, int]:
    """Points of a text file whose blocks each start with a count line; (points, sum of counts)."""
    counts: list[int] = []

    def data_lines() -> Iterator[str]:
        for lineno, line in enumerate(io.StringIO(text), start=1):
            s = line.strip()
            if s.isdigit():
                counts.append(int(s))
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
        is_count = len(tokens) == 1 and tokens[0].isdigit()
        if lineno <= skiprows:
            declared += int(tokens[0]) if is_count else 0
            continue
        if not tokens:
            continue
        if is_count:
            declared += int(tokens[0])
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
