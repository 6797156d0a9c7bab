"""Point-cloud readers (PLY, PCD, XYZ/PTS/TXT/CSV, NPY, LAS/LAZ, E57) and a PLY writer.

The readers are our own, in numpy: they check every count a header declares
against the file's size *before* allocating anything (an upload that claims 10^9
vertices in 100 bytes must fail at once, not after a 24 GB allocation), and
their errors are :class:`~hks.errors.InvalidCloudError` sentences that name the
problem (and, for text, the line).  ``binary_compressed`` PCD is decoded here
too (:mod:`hks.lzf`, its sizes checked against the header first): Open3D's
decoder read past its buffers on a lying header.

Scanner formats use their reference libraries, imported only when such a file
is read (the optional ``scanners`` extra): LAS and LAZ with laspy (LAZ through
its lazrs backend; scaled and offset coordinates, the declared point count
checked before reading), E57 with pye57 (every scan of the file, each with its
pose applied, in file order; points flagged invalid are skipped, so a row of
an E57 file is its row among the valid points).

``load_points`` returns raw float64 xyz (no cleaning, NaN kept);
``read_point_cloud`` adds :func:`hks.cleaning.clean_points`.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import re
import struct
import tempfile
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from struct import error as struct_error
from struct import unpack_from as struct_unpack_from
from typing import IO, Any, BinaryIO, Literal

import numpy as np

from . import lzf
from .cleaning import PointCloud, clean_points
from .errors import InvalidCloudError, UnsupportedFormatError

SUPPORTED_FORMATS = ("ply", "pcd", "xyz", "pts", "csv", "npy", "txt", "las", "laz", "e57")
TEXT_FORMATS = ("xyz", "pts", "csv", "txt")

# bytes read for sniffing; also how far a text header row / count line is looked for
_HEAD_BYTES = 64 * 1024
# a PLY/PCD header longer than this is not a header (protects against endless comments)
_MAX_HEADER_BYTES = 16 * 1024 * 1024
# NPY bodies above this are memory-mapped when read from a path (only xyz is copied)
_MMAP_BYTES = 32 * 1024 * 1024

# magic numbers of formats people upload by mistake, to name them in the error
_FOREIGN_MAGIC: tuple[tuple[bytes, str], ...] = (
    (b"PK\x03\x04", "a ZIP archive (or NPZ)"),
    (b"\x1f\x8b", "a gzip-compressed file"),
    (b"BZh", "a bzip2-compressed file"),
    (b"\xfd7zXZ", "an xz-compressed file"),
    (b"7z\xbc\xaf", "a 7-Zip archive"),
    (b"\x89HDF", "an HDF5 file"),
    (b"%PDF", "a PDF document"),
    (b"\x89PNG", "a PNG image"),
    (b"\xff\xd8\xff", "a JPEG image"),
    (b"solid ", "an ASCII STL mesh"),
    (b"ISO-10303", "a STEP CAD file"),
)

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_NUMPY_TO_PLY = {
    "i1": "char",
    "u1": "uchar",
    "i2": "short",
    "u2": "ushort",
    "i4": "int",
    "u4": "uint",
    "f4": "float",
    "f8": "double",
}


# --------------------------------------------------------------------------- public API


def sniff_format(head: bytes, filename: str | os.PathLike[str] | None = None) -> str:
    """Guess a point-cloud file's format from its first bytes.

    Parameters
    ----------
    head : bytes
        The start of the file (a few kilobytes are plenty).
    filename : str or path, optional
        Its name; the extension decides between the text formats and is checked
        against the magic of the binary ones.

    Returns
    -------
    str
        One of :data:`SUPPORTED_FORMATS`.

    Raises
    ------
    InvalidCloudError
        The file is empty, or its name says PLY/PCD/NPY but its bytes do not.
    UnsupportedFormatError
        The bytes are another format (ZIP, LAS, E57, STL, ...) or unreadable binary.
    """
    if not head:
        raise InvalidCloudError("the file is empty")
    ext = _extension(filename)
    if head.startswith(b"ply") and head[3:4] in (b"\n", b"\r"):
        return "ply"
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if _looks_like_pcd(head):
        return "pcd"
    if head.startswith(b"LASF"):
        return _las_or_laz(head, ext)
    if head.startswith(b"ASTM-E57"):
        return "e57"
    if head.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise UnsupportedFormatError(
            "the file is UTF-16 text; save it as UTF-8 or ASCII text", detected="utf-16"
        )
    for magic, what in _FOREIGN_MAGIC:
        if head.startswith(magic):
            raise UnsupportedFormatError(
                f"the file looks like {what}, which is not a supported point-cloud format "
                f"(supported: {', '.join(SUPPORTED_FORMATS)})",
                detected=what,
            )
    if ext in ("ply", "pcd", "npy", "las", "laz", "e57"):
        expected = {
            "ply": "the line 'ply'",
            "pcd": "a PCD header",
            "npy": "the NumPy magic '\\x93NUMPY'",
            "las": "the signature 'LASF'",
            "laz": "the signature 'LASF'",
            "e57": "the signature 'ASTM-E57'",
        }[ext]
        kind = "binary data" if _is_binary(head) else "text"
        raise InvalidCloudError(
            f"the file is named .{ext} but is not a {ext.upper()} file: it does not start "
            f"with {expected} (it starts with {kind}: {_preview(head)})",
            format=ext,
        )
    if _is_binary(head):
        raise UnsupportedFormatError(
            "the file contains binary data that is not a PLY, PCD or NPY point cloud "
            f"(it starts with {_preview(head)}); supported formats: "
            f"{', '.join(SUPPORTED_FORMATS)}"
        )
    if ext in TEXT_FORMATS:
        return ext
    first = _first_content_line(head.decode("utf-8", errors="replace"))
    tokens = first.replace(",", " ").split()
    if tokens and tokens[0] in ("v", "vn", "vt", "f", "o", "g", "mtllib", "usemtl"):
        raise UnsupportedFormatError(
            "the file looks like a Wavefront OBJ mesh, which is not a supported point-cloud "
            f"format (supported: {', '.join(SUPPORTED_FORMATS)})",
            detected="obj",
        )
    if "," in first:
        return "csv"
    if len(tokens) == 1 and _is_count(tokens[0]):
        return "pts"
    return "xyz"


def load_points(
    path_or_file: str | os.PathLike[str] | BinaryIO,
    *,
    format: str | None = None,
    max_points: int | None = None,
) -> np.ndarray:
    """Read the xyz coordinates of a point-cloud file, without cleaning.

    Parameters
    ----------
    path_or_file : str, path or binary file object
        A file object must be opened in binary mode; it is read from its start.
    format : str, optional
        One of :data:`SUPPORTED_FORMATS`; sniffed from the bytes and name when omitted.
    max_points : int, optional
        Refuse files with more points.  Formats with a header (PLY, PCD, NPY,
        PTS with a count line) are refused from the header, before the body is read.

    Returns
    -------
    ndarray of shape (n, 3), float64
        File order; NaN/Inf are passed through (cleaning rejects them).

    Raises
    ------
    InvalidCloudError, UnsupportedFormatError
    """
    return _load(path_or_file, format, max_points).points


def load_file(
    path_or_file: str | os.PathLike[str] | BinaryIO,
    *,
    format: str | None = None,
    max_points: int | None = None,
) -> LoadedPoints:
    """Like :func:`load_points`, with the detected format and the reader's warnings."""
    return _load(path_or_file, format, max_points)


def read_point_cloud(
    path: str | os.PathLike[str] | BinaryIO,
    *,
    format: str | None = None,
    max_points: int | None = None,
    **clean_kwargs: Any,
) -> PointCloud:
    """Read and clean a point-cloud file.

    Parameters
    ----------
    path : str, path or binary file object
    format : str, optional
        See :func:`load_points`.
    max_points : int, optional
        See :func:`load_points`; also passed to :func:`~hks.cleaning.clean_points`.
    **clean_kwargs
        Passed to :func:`~hks.cleaning.clean_points` (``dedup_tolerance``,
        ``remove_outliers``, ``voxel_size``, ``min_points``, ...).

    Returns
    -------
    PointCloud
        With ``format`` set and the reader's warnings before the cleaner's.
        ``input_index`` indexes the points in file order.
    """
    loaded = load_file(path, format=format, max_points=max_points)
    cloud = clean_points(loaded.points, max_points=max_points, **clean_kwargs)
    return dataclasses.replace(
        cloud, format=loaded.format, warnings=(*loaded.warnings, *cloud.warnings)
    )


def write_ply(
    path: str | os.PathLike[str] | BinaryIO,
    points: np.ndarray,
    *,
    binary: bool = True,
    fields: dict[str, np.ndarray] | None = None,
    big_endian: bool = False,
) -> None:
    """Write points (and optional per-point scalars) as a PLY vertex element.

    Parameters
    ----------
    path : str, path or binary file object
    points : array_like of shape (n, 3)
        float32 is written as ``float``, anything else as ``double``.
    binary : bool
        Binary (default) or ASCII.  ASCII writes floats with 17 significant
        digits, so float64 round-trips exactly.
    fields : dict of str to array_like of shape (n,), optional
        Extra vertex properties, e.g. ``{"intensity": ..., "red": uint8 array}``;
        dtypes map to PLY types (64-bit integers are written as 32-bit ``int``/
        ``uint`` and must fit, bool as ``uchar``, float16 as ``float``).
    big_endian : bool
        For binary files: ``binary_big_endian`` instead of little-endian.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.dtype.kind not in "iuf":
        raise ValueError(f"points must be a real (n, 3) array, got {pts.dtype} {pts.shape}")
    n = pts.shape[0]
    coord = "f4" if pts.dtype == np.float32 else "f8"
    columns: list[tuple[str, np.ndarray, str]] = [
        (name, pts[:, j].astype(coord), coord) for j, name in enumerate("xyz")
    ]
    for name, values in (fields or {}).items():
        arr = np.asarray(values)
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name) or name in "xyz":
            raise ValueError(f"invalid PLY property name {name!r}")
        if arr.shape != (n,):
            raise ValueError(f"field {name!r} has shape {arr.shape}, expected ({n},)")
        code = _ply_code_for(arr.dtype)
        if (
            arr.dtype.kind in "iu"
            and arr.size
            and not (np.iinfo(code).min <= arr.min() and arr.max() <= np.iinfo(code).max)
        ):
            raise ValueError(f"field {name!r} has values outside the range of PLY {code}")
        columns.append((name, arr.astype(code), code))
    fmt = ("binary_big_endian" if big_endian else "binary_little_endian") if binary else "ascii"
    header = ["ply", f"format {fmt} 1.0", "comment written by hks", f"element vertex {n}"]
    header += [f"property {_NUMPY_TO_PLY[code]} {name}" for name, _, code in columns]
    header.append("end_header")
    head = ("\n".join(header) + "\n").encode("ascii")
    if binary:
        order = ">" if big_endian else "<"
        dtype = np.dtype([(name, order + code) for name, _, code in columns])
        rec = np.empty(n, dtype=dtype)
        for name, values, _ in columns:
            rec[name] = values
        body = rec.tobytes()
    else:
        buf = io.StringIO()
        table = np.empty((n, len(columns)), dtype=object)
        fmts = []
        for j, (_, values, code) in enumerate(columns):
            table[:, j] = values
            fmts.append("%.17g" if code[0] == "f" else "%d")
        if n:
            np.savetxt(buf, table, fmt=fmts, delimiter=" ")
        body = buf.getvalue().encode("ascii")
    if hasattr(path, "write"):
        path.write(head)
        path.write(body)
    else:
        with open(path, "wb") as f:
            f.write(head)
            f.write(body)


# --------------------------------------------------------------------------- dispatch


@dataclass
class LoadedPoints:
    """Raw points as read (file order, uncleaned), the format, the reader's warnings."""

    points: np.ndarray
    format: str
    warnings: list[str]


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


def _load(
    path_or_file: str | os.PathLike[str] | BinaryIO, format: str | None, max_points: int | None
) -> LoadedPoints:
    src = _Source(path_or_file)
    try:
        if src.size == 0:
            raise InvalidCloudError("the file is empty")
        if format is None:
            fmt = sniff_format(src.read_at(0, _HEAD_BYTES), src.name)
        else:
            fmt = format.lower().lstrip(".")
            if fmt not in SUPPORTED_FORMATS:
                raise UnsupportedFormatError(
                    f"format {format!r} is not supported (supported: "
                    f"{', '.join(SUPPORTED_FORMATS)})",
                    format=format,
                )
        warn: list[str] = []
        if fmt == "ply":
            pts = _read_ply(src, max_points)
        elif fmt == "pcd":
            pts = _read_pcd(src, max_points, warn)
        elif fmt == "npy":
            pts = _read_npy(src, max_points)
        elif fmt in ("las", "laz"):
            pts = _read_las(src, max_points)
        elif fmt == "e57":
            pts = _read_e57(src, max_points, warn)
        else:
            pts = _read_text(src, fmt, max_points, warn)
    finally:
        src.close()
    if max_points is not None and pts.shape[0] > max_points:
        raise InvalidCloudError(
            f"the file has {pts.shape[0]} points; the limit is {max_points}",
            n_points=int(pts.shape[0]),
            max_points=max_points,
        )
    return LoadedPoints(np.ascontiguousarray(pts, dtype=np.float64), fmt, warn)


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


# --------------------------------------------------------------------------- PLY


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list[tuple[str, str]]  # (name, numpy code); list properties have code "list"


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


_PLY_END = re.compile(rb"(?m)^end_header[ \t]*(\r?\n|\Z)")


def _read_ply(src: _Source, max_points: int | None) -> np.ndarray:
    head = src.read_at(0, 5)
    if not (head.startswith(b"ply") and head[3:4] in (b"\n", b"\r")):
        raise InvalidCloudError(
            f"not a PLY file: it does not start with the line 'ply' "
            f"(it starts with {_preview(src.read_at(0, 64))})"
        )
    data, m = _read_header(src, _PLY_END, "PLY", "end_header")
    body_start = m.end()
    lines = data[: m.start()].decode("ascii", errors="replace").splitlines()
    fmt, elements = _parse_ply_header(lines)
    n_header_lines = len(lines) + 1

    idx = next((i for i, e in enumerate(elements) if e.name == "vertex"), None)
    if idx is None:
        raise InvalidCloudError("the PLY file has no 'vertex' element")
    vertex = elements[idx]
    names = [p for p, _ in vertex.props]
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise InvalidCloudError(
            f"the PLY vertex element has no {', '.join(missing)} "
            f"propert{'y' if len(missing) == 1 else 'ies'} "
            f"(it has: {', '.join(names) or 'none'})"
        )
    if len(set(names)) != len(names):
        raise InvalidCloudError("the PLY vertex element declares a property twice")
    if any(code == "list" for _, code in vertex.props):
        raise InvalidCloudError(
            "the PLY vertex element has a list property; only scalar "
            "vertex properties are supported"
        )
    _check_declared(vertex.count, max_points)
    available = src.size - body_start

    if fmt == "ascii":
        return _read_ply_ascii(src, body_start, available, elements, idx, n_header_lines)

    order = "<" if fmt == "binary_little_endian" else ">"
    skip = 0
    for e in elements[:idx]:
        if any(code == "list" for _, code in e.props):
            if e.count == 0:
                continue
            raise InvalidCloudError(
                f"the PLY element {e.name!r} comes before 'vertex' and has list properties, "
                "which cannot be skipped in a binary file; write the vertex element first"
            )
        skip += e.count * sum(np.dtype(code).itemsize for _, code in e.props)
    dtype = np.dtype([(p, order + code) for p, code in vertex.props])
    need = vertex.count * dtype.itemsize
    if available - skip < need:
        raise _truncated(vertex.count, "vertices", dtype.itemsize, max(available - skip, 0))
    data = src.read_at(body_start + skip, need)
    if len(data) < need:  # the stream shrank under us
        raise _truncated(vertex.count, "vertices", dtype.itemsize, len(data))
    rec = np.frombuffer(data, dtype=dtype, count=vertex.count)
    return _xyz_from_records(rec)


def _parse_ply_header(lines: list[str]) -> tuple[str, list[_PlyElement]]:
    fmt: str | None = None
    elements: list[_PlyElement] = []
    for lineno, raw in enumerate(lines[1:], start=2):
        tok = raw.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        key = tok[0]
        where = f"PLY header line {lineno} ({raw.strip()[:80]!r})"
        if key == "format":
            if len(tok) < 2 or tok[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise InvalidCloudError(
                    f"{where}: unknown PLY format; expected ascii, "
                    "binary_little_endian or binary_big_endian"
                )
            fmt = tok[1]
        elif key == "element":
            if len(tok) != 3 or not _is_count(tok[2]):
                raise InvalidCloudError(f"{where}: expected 'element <name> <count>'")
            elements.append(_PlyElement(tok[1], _count_of(tok[2]), []))
        elif key == "property":
            if not elements:
                raise InvalidCloudError(f"{where}: property before any element")
            if len(tok) == 5 and tok[1] == "list":
                if tok[2] not in _PLY_TYPES or tok[3] not in _PLY_TYPES:
                    raise InvalidCloudError(f"{where}: unknown PLY type")
                elements[-1].props.append((tok[4], "list"))
            elif len(tok) == 3 and tok[1] in _PLY_TYPES:
                elements[-1].props.append((tok[2], _PLY_TYPES[tok[1]]))
            else:
                raise InvalidCloudError(
                    f"{where}: expected 'property <type> <name>' with a "
                    f"type among {', '.join(sorted(set(_PLY_TYPES)))}"
                )
        else:
            raise InvalidCloudError(f"{where}: unknown PLY header keyword {key!r}")
    if fmt is None:
        raise InvalidCloudError("the PLY header has no 'format' line")
    return fmt, elements


def _read_ply_ascii(
    src: _Source,
    body_start: int,
    available: int,
    elements: list[_PlyElement],
    idx: int,
    n_header_lines: int,
) -> np.ndarray:
    vertex = elements[idx]
    n_props = len(vertex.props)
    skip_lines = sum(e.count for e in elements[:idx])
    # a vertex line is at least one digit per property plus a separator or newline each
    min_bytes = 2 * n_props
    if vertex.count * min_bytes > available:
        raise InvalidCloudError(
            f"truncated: header declares {vertex.count} ASCII vertices (at least {min_bytes} "
            f"bytes each), file has only {available} bytes of data",
            declared=vertex.count,
            available=available,
        )
    if vertex.count == 0:
        return np.empty((0, 3))
    names = [p for p, _ in vertex.props]
    cols = tuple(names.index(c) for c in "xyz")
    text = _decode(src.read_at(body_start))
    pts = _loadtxt(
        text,
        delimiter=None,
        skiprows=skip_lines,
        usecols=cols,
        max_rows=vertex.count,
        first_lineno=n_header_lines + 1,
        comments=None,
        min_tokens=n_props,
    )
    if pts.shape[0] < vertex.count:
        raise InvalidCloudError(
            f"truncated: header declares {vertex.count} vertices, file has only "
            f"{pts.shape[0]} vertex lines",
            declared=vertex.count,
            found=int(pts.shape[0]),
        )
    return pts


def _xyz_from_records(rec: np.ndarray) -> np.ndarray:
    out = np.empty((rec.shape[0], 3), dtype=np.float64)
    for j, c in enumerate("xyz"):
        out[:, j] = rec[c]  # converts byte order and type in one pass
    return out


def _ply_code_for(dtype: np.dtype[Any]) -> str:
    if dtype.kind == "f":
        return "f4" if dtype.itemsize <= 4 else "f8"
    if dtype.kind == "b":
        return "u1"
    if dtype.kind in "iu":
        return f"{dtype.kind}{min(dtype.itemsize, 4)}"
    raise ValueError(f"cannot write a field of dtype {dtype} to PLY")


# --------------------------------------------------------------------------- PCD

_PCD_END = re.compile(rb"(?m)^DATA[ \t]+(\S+)[ \t]*(\r?\n|\Z)")


def _read_pcd(src: _Source, max_points: int | None, warn: list[str]) -> np.ndarray:
    data, m = _read_header(src, _PCD_END, "PCD", "DATA")
    header_lines = data[: m.start()].decode("ascii", errors="replace").splitlines()
    data_kind = m.group(1).decode("ascii", errors="replace").lower()
    body_start = m.end()
    n_header_lines = len(header_lines) + 1

    h: dict[str, list[str]] = {}
    for raw in header_lines:
        tok = raw.split()
        if not tok or tok[0].startswith("#"):
            continue
        h[tok[0].upper()] = tok[1:]
    fields = h.get("FIELDS")
    if not fields:
        raise InvalidCloudError("the PCD header has no FIELDS line")
    nf = len(fields)
    sizes = _pcd_ints(h, "SIZE", nf, None)
    types = h.get("TYPE")
    if types is None or len(types) != nf:
        raise InvalidCloudError(f"the PCD header's TYPE line must list {nf} types (one per field)")
    counts = _pcd_ints(h, "COUNT", nf, 1)
    if any(c > _MAX_PCD_COUNT for c in counts):
        raise InvalidCloudError(
            f"the PCD header's COUNT line asks for more than {_MAX_PCD_COUNT} values in one field"
        )
    width = _pcd_ints(h, "WIDTH", 1, None)[0] if "WIDTH" in h else None
    height = _pcd_ints(h, "HEIGHT", 1, 1)[0] if "HEIGHT" in h else 1
    if "POINTS" in h:
        n = _pcd_ints(h, "POINTS", 1, None)[0]
        if width is not None and width * height != n:
            warn.append(
                f"the PCD header's WIDTH x HEIGHT ({width} x {height}) differs from "
                f"POINTS ({n}); POINTS was used"
            )
    elif width is not None:
        n = width * height
    else:
        raise InvalidCloudError("the PCD header has neither POINTS nor WIDTH")
    twice = sorted({f for f in fields if f != "_" and fields.count(f) > 1})
    if twice:  # PCL pads with fields named "_"; any other name must be unique
        raise InvalidCloudError(
            f"the PCD header's FIELDS line names {', '.join(twice)} more than once "
            f"({' '.join(fields)})"
        )
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        raise InvalidCloudError(
            f"the PCD file has no {', '.join(missing)} field (it has: {', '.join(fields)})"
        )
    codes = []
    for name, t, size in zip(fields, types, sizes, strict=True):
        code = {"F": "f", "I": "i", "U": "u"}.get(t.upper(), "?") + str(size)
        if code not in ("f4", "f8", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8"):
            raise InvalidCloudError(
                f"the PCD field {name!r} has unsupported TYPE {t} with SIZE {size}"
            )
        codes.append(code)
    for c in "xyz":
        if counts[fields.index(c)] != 1:
            raise InvalidCloudError(
                f"the PCD field {c} has COUNT {counts[fields.index(c)]}; expected 1"
            )
    _check_declared(n, max_points)
    available = src.size - body_start

    if data_kind == "ascii":
        n_tokens = sum(counts)
        min_bytes = 2 * n_tokens
        if n * min_bytes > available:
            raise InvalidCloudError(
                f"truncated: header declares {n} ASCII points (at least {min_bytes} bytes "
                f"each), file has only {available} bytes of data",
                declared=n,
                available=available,
            )
        if n == 0:
            return np.empty((0, 3))
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        cols = tuple(int(starts[fields.index(c)]) for c in "xyz")
        pts = _loadtxt(
            _decode(src.read_at(body_start)),
            delimiter=None,
            skiprows=0,
            usecols=cols,
            max_rows=n,
            first_lineno=n_header_lines + 1,
            comments=None,
            min_tokens=n_tokens,
        )
        if pts.shape[0] < n:
            raise InvalidCloudError(
                f"truncated: header declares {n} points, file has only {pts.shape[0]} point lines",
                declared=n,
                found=int(pts.shape[0]),
            )
        return pts
    if data_kind == "binary":
        # PCL writes padding fields all named "_"; numpy needs unique names
        names = [f if f in "xyz" else f"f{i}_{f}" for i, f in enumerate(fields)]
        dtype = np.dtype(
            [
                (nm, "<" + code, (cnt,)) if cnt > 1 else (nm, "<" + code)
                for nm, code, cnt in zip(names, codes, counts, strict=True)
            ]
        )
        need = n * dtype.itemsize
        if available < need:
            raise _truncated(n, "points", dtype.itemsize, available)
        body = src.read_at(body_start, need)
        if len(body) < need:
            raise _truncated(n, "points", dtype.itemsize, len(body))
        return _xyz_from_records(np.frombuffer(body, dtype=dtype, count=n))
    if data_kind == "binary_compressed":
        return _read_pcd_compressed(src, body_start, n, fields, codes, counts)
    raise UnsupportedFormatError(
        f"PCD 'DATA {data_kind}' is not supported (expected ascii, binary or binary_compressed)"
    )


#: values of one PCD field per point (PCL's feature histograms have up to 308)
_MAX_PCD_COUNT = 100_000


def _pcd_ints(h: dict[str, list[str]], key: str, n: int, default: int | None) -> list[int]:
    if key not in h:
        if default is None:
            raise InvalidCloudError(f"the PCD header has no {key} line")
        return [default] * n
    vals = h[key]
    if len(vals) != n or not all(_is_count(v) for v in vals):
        raise InvalidCloudError(
            f"the PCD header's {key} line must list {n} non-negative "
            f"integer{'s' if n > 1 else ''}, got {' '.join(vals)!r}"
        )
    return [_count_of(v) for v in vals]


def _read_pcd_compressed(
    src: _Source,
    body_start: int,
    n: int,
    fields: list[str],
    codes: list[str],
    counts: list[int],
) -> np.ndarray:
    """binary_compressed PCD: two little-endian uint32 (compressed and uncompressed
    size), then LZF of the fields one after the other (all x, then all y, ...).

    Both sizes are checked against the header and the file before decoding, and
    the decoder (:mod:`hks.lzf`) checks every run against its buffers.
    """
    point_bytes = sum(int(c[1:]) * k for c, k in zip(codes, counts, strict=True))
    available = src.size - body_start
    if available < 8:
        raise _truncated(n, "points", point_bytes, max(available, 0))
    compressed, uncompressed = struct.unpack("<II", src.read_at(body_start, 8))
    if uncompressed != n * point_bytes:
        raise InvalidCloudError(
            f"the binary_compressed PCD body declares {uncompressed} bytes uncompressed; "
            f"the header's {n} points of {point_bytes} bytes need {n * point_bytes}",
            declared=n,
            uncompressed=uncompressed,
        )
    if compressed > available - 8:
        raise InvalidCloudError(
            f"truncated: the binary_compressed PCD body declares {compressed} compressed "
            f"bytes, the file has {available - 8}",
            compressed=compressed,
            available=available - 8,
        )
    if n == 0:
        return np.empty((0, 3))
    try:
        raw = lzf.decompress(src.read_at(body_start + 8, compressed), uncompressed)
    except lzf.LZFError as exc:
        raise InvalidCloudError(f"the binary_compressed PCD body is corrupt: {exc}") from None
    out = np.empty((n, 3), dtype=np.float64)
    offset = 0
    for name, code, cnt in zip(fields, codes, counts, strict=True):
        if name in ("x", "y", "z"):
            col = np.frombuffer(raw, dtype="<" + code, count=n, offset=offset)
            out[:, "xyz".index(name)] = col
        offset += n * int(code[1:]) * cnt
    return out


# --------------------------------------------------------------------------- NPY


def _read_npy(src: _Source, max_points: int | None) -> np.ndarray:
    fmt = np.lib.format
    src.f.seek(0)
    try:
        version = fmt.read_magic(src.f)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(src.f)
        else:
            # 3.0 differs from 2.0 only by allowing utf-8 field names
            shape, fortran, dtype = fmt.read_array_header_2_0(src.f)
    except (ValueError, OSError, SyntaxError) as exc:
        raise InvalidCloudError(f"the NPY header is not valid: {exc}") from exc
    offset = src.f.tell()
    if any(not isinstance(d, int) or d < 0 for d in shape):
        raise InvalidCloudError(f"the NPY header declares an impossible shape {shape}")
    if dtype.hasobject:
        raise InvalidCloudError(
            "the NPY file holds Python objects, which are not loaded (only numeric arrays)"
        )
    if dtype.names is not None:
        if len(shape) != 1:
            raise InvalidCloudError(f"a structured NPY array must be 1-D, got shape {shape}")
        missing = [c for c in "xyz" if c not in dtype.names]
        if missing:
            raise InvalidCloudError(
                f"the structured NPY array has no {', '.join(missing)} "
                f"field (it has: {', '.join(dtype.names)})"
            )
        for c in "xyz":
            sub = dtype[c]
            if sub.kind not in "iuf" or sub.shape:
                raise InvalidCloudError(f"the NPY field {c} is not a real scalar ({sub})")
    else:
        if dtype.kind not in "iuf":
            raise InvalidCloudError(f"the NPY array has dtype {dtype}; expected real numbers")
        if len(shape) != 2 or shape[1] < 3:
            raise InvalidCloudError(
                f"the NPY array has shape {shape}; expected (n, 3) or "
                "(n, k) with k >= 3 (the first 3 columns are x, y, z)"
            )
    n = int(shape[0])
    _check_declared(n, max_points)
    count = math.prod(shape)
    need = count * dtype.itemsize
    available = src.size - offset
    if available < need:
        row = dtype.itemsize * (1 if len(shape) == 1 else int(shape[1]))
        raise _truncated(n, "rows", row, available)
    order: Literal["C", "F"] = "F" if fortran else "C"
    dims = tuple(int(s) for s in shape)
    arr: np.ndarray
    if src.path is not None and need > _MMAP_BYTES:
        arr = np.memmap(src.path, dtype=dtype, mode="r", offset=offset, shape=dims, order=order)
    else:
        buf = src.read_at(offset, need)
        arr = np.frombuffer(buf, dtype=dtype, count=count).reshape(dims, order=order)
    if dtype.names is not None:
        return _xyz_from_records(arr)
    return np.array(arr[:, :3], dtype=np.float64)


# --------------------------------------------------------------------------- LAS / LAZ

_SCANNERS_HINT = "install the scanner formats with: pip install 'hks-service[scanners]'"


def _las_or_laz(head: bytes, ext: str | None) -> str:
    """LAS 1.x public header: the point data format id is byte 104; LAZ sets its bit 7."""
    _check_las_header(head)
    return "laz" if head[104] & 0x80 else "las"


def _check_las_header(head: bytes) -> None:
    """Refuse a 'LASF' header whose fields cannot be (before laspy sees it: laspy
    loops over whatever VLR count a garbage header declares)."""
    if len(head) < 227:
        raise InvalidCloudError(f"truncated LAS header: {len(head)} bytes, at least 227 needed")
    major, minor = head[24], head[25]
    (header_size,) = struct_unpack_from("<H", head, 94)
    offset, n_vlrs = struct_unpack_from("<II", head, 96)
    fmt_id = head[104] & 0x3F
    why = None
    if major != 1 or minor > 4:
        why = f"version {major}.{minor} (LAS 1.0 to 1.4 are read)"
    elif header_size < 227 or offset < header_size:
        why = f"header size {header_size} and point data offset {offset}"
    elif n_vlrs * 54 > offset - header_size:  # VLRs lie between the header and the points
        why = f"{n_vlrs} VLRs declared in {offset - header_size} bytes"
    elif fmt_id > 10:
        why = f"point data format {fmt_id}"
    if why is not None:
        raise InvalidCloudError(f"the file starts with 'LASF' but is not a valid LAS header: {why}")


def _read_las(src: _Source, max_points: int | None) -> np.ndarray:
    try:
        import laspy
    except ImportError as exc:  # pragma: no cover - laspy is in the dev extra
        raise UnsupportedFormatError(
            f"reading LAS/LAZ files needs laspy; {_SCANNERS_HINT}", format="las"
        ) from exc
    _check_las_header(src.read_at(0, 512))
    src.f.seek(0)
    try:
        with laspy.open(src.f, closefd=False) as reader:
            n = int(reader.header.point_count)
            _check_declared(n, max_points)
            las = reader.read()
    except InvalidCloudError:
        raise
    except laspy.errors.LaspyException as exc:
        msg = str(exc)
        if "backend" in msg.lower() or ("laz" in msg.lower() and "support" in msg.lower()):
            raise UnsupportedFormatError(
                f"cannot decompress this LAZ file ({msg}); {_SCANNERS_HINT}", format="laz"
            ) from exc
        raise InvalidCloudError(f"the LAS/LAZ file could not be read: {msg}") from exc
    except (ValueError, OSError, EOFError, struct_error) as exc:
        raise InvalidCloudError(
            f"the LAS/LAZ file could not be read (truncated or corrupt?): {exc}"
        ) from exc
    pts = np.stack(
        [
            np.asarray(las.x, dtype=np.float64),
            np.asarray(las.y, dtype=np.float64),
            np.asarray(las.z, dtype=np.float64),
        ],
        axis=1,
    )
    if pts.shape[0] != n:
        raise InvalidCloudError(
            f"truncated: the LAS header declares {n} points, {pts.shape[0]} were read",
            declared=n,
            found=int(pts.shape[0]),
        )
    return pts


# --------------------------------------------------------------------------- E57


def _read_e57(src: _Source, max_points: int | None, warn: list[str]) -> np.ndarray:
    try:
        import pye57
    except ImportError as exc:  # pragma: no cover - pye57 is in the dev extra
        raise UnsupportedFormatError(
            f"reading E57 files needs pye57; {_SCANNERS_HINT}", format="e57"
        ) from exc
    tmp: str | None = None
    path = src.path
    if path is None:  # libE57Format reads files, not streams
        fd, tmp = tempfile.mkstemp(suffix=".e57")
        with os.fdopen(fd, "wb") as out:
            src.f.seek(0)
            while chunk := src.f.read(1 << 20):
                out.write(chunk)
        path = tmp
    try:
        try:
            e57 = pye57.E57(path)
        except Exception as exc:  # libE57Format raises its own E57Exception
            raise InvalidCloudError(f"the E57 file could not be opened: {exc}") from exc
        try:
            n_scans = e57.scan_count
            if n_scans == 0:
                raise InvalidCloudError("the E57 file holds no 3D scans")
            declared = sum(int(e57.get_header(i).point_count) for i in range(n_scans))
            _check_declared(declared, max_points)
            parts = []
            for i in range(n_scans):
                try:
                    data = e57.read_scan(i, ignore_missing_fields=True, transform=True)
                except (ValueError, KeyError, RuntimeError) as exc:
                    raise InvalidCloudError(
                        f"scan {i} of the E57 file could not be read: {exc}", scan=i
                    ) from exc
                except Exception as exc:
                    raise InvalidCloudError(
                        f"scan {i} of the E57 file could not be read "
                        f"(truncated or corrupt?): {exc}",
                        scan=i,
                    ) from exc
                parts.append(
                    np.stack(
                        [np.asarray(data[f"cartesian{c}"], dtype=np.float64) for c in "XYZ"], axis=1
                    )
                )
        finally:
            e57.close()
    finally:
        if tmp is not None:
            os.unlink(tmp)
    pts = np.concatenate(parts) if parts else np.empty((0, 3))
    if n_scans > 1:
        warn.append(f"merged {n_scans} E57 scans ({pts.shape[0]} points), each with its pose")
    if pts.shape[0] < declared:
        warn.append(f"skipped {declared - pts.shape[0]} E57 points flagged invalid")
    return pts


# --------------------------------------------------------------------------- text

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


def _extension(filename: str | os.PathLike[str] | None) -> str | None:
    if filename is None:
        return None
    suffix = Path(os.fspath(filename)).suffix.lower().lstrip(".")
    return suffix or None


def _looks_like_pcd(head: bytes) -> bool:
    if head.startswith(b"# .PCD"):
        return True
    for line in head.split(b"\n", 64)[:64]:
        s = line.strip()
        if not s or s.startswith(b"#"):
            continue
        return s.startswith((b"VERSION", b"FIELDS"))
    return False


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
