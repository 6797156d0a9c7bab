"""PLY: the reader (ascii and both binary byte orders) and our writer."""

from __future__ import annotations

import io
import os
import re
from dataclasses import dataclass
from typing import Any, BinaryIO

import numpy as np

from ..errors import InvalidCloudError
from .source import (
    _check_declared,
    _count_of,
    _decode,
    _is_count,
    _preview,
    _read_header,
    _Source,
    _truncated,
    _xyz_from_records,
)
from .text import _loadtxt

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


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list[tuple[str, str]]  # (name, numpy code); list properties have code "list"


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


def _ply_code_for(dtype: np.dtype[Any]) -> str:
    if dtype.kind == "f":
        return "f4" if dtype.itemsize <= 4 else "f8"
    if dtype.kind == "b":
        return "u1"
    if dtype.kind in "iu":
        return f"{dtype.kind}{min(dtype.itemsize, 4)}"
    raise ValueError(f"cannot write a field of dtype {dtype} to PLY")


def _read_ply_faces(src: _Source, n_vertices: int, max_points: int | None) -> np.ndarray | None:
    """The PLY's triangles (:func:`hks.io.mesh.read_ply_faces`), or None for a point cloud."""
    from .mesh import read_ply_faces

    data, m = _read_header(src, _PLY_END, "PLY", "end_header")
    lines = data[: m.start()].decode("ascii", errors="replace").splitlines()
    fmt, elements = _parse_ply_header(lines)
    sizes = [
        (
            e.name,
            e.count,
            None
            if any(code == "list" for _, code in e.props)
            else sum(np.dtype(code).itemsize for _, code in e.props),
        )
        for e in elements
    ]
    return read_ply_faces(src, lines, m.end(), fmt, sizes, n_vertices, max_points)
