"""PCD (PCL's format): ascii, binary and binary_compressed, all decoded here.

binary_compressed is LZF (:mod:`hks.lzf`, bounds-checked); its compressed size is
checked against the file and its uncompressed size against POINTS x the point size
before a byte is decoded (Open3D's decoder, used before, read past its buffers on
a lying header and returned the worker's heap as points)."""

from __future__ import annotations

import re
import struct

import numpy as np

from .. import lzf
from ..errors import InvalidCloudError, UnsupportedFormatError
from .source import (
    _check_declared,
    _count_of,
    _decode,
    _is_count,
    _read_header,
    _Source,
    _truncated,
    _xyz_from_records,
)
from .text import _loadtxt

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
