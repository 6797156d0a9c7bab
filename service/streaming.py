"""Streaming big arrays out of memory maps, as JSON or as .npy, a slab at a time.

A (1e5, 100) signature is 80 MB as float64 and ~190 MB as JSON: building either
whole in a handler would hold it all in memory at once.  These generators read
``ROWS`` rows at a time from the memory map and encode each slab on its own.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Iterator, Sequence

import numpy as np
import orjson

ROWS = 8192


def json_rows(n_rows: int, slab: Callable[[int, int], np.ndarray]) -> Iterator[bytes]:
    """The rows ``slab(i, j)`` for consecutive ranges, as the body of a JSON list.

    orjson encodes float64 arrays ~20x faster than ``json.dumps(a.tolist())``
    (100k values: ~10 ms against ~110 ms), with the same shortest round-trip
    representation of each float.
    """
    for i in range(0, n_rows, ROWS):
        block = np.ascontiguousarray(slab(i, min(i + ROWS, n_rows)))
        text = orjson.dumps(block, option=orjson.OPT_SERIALIZE_NUMPY)[1:-1]
        yield (b"," + text) if i else text


def json_object(
    prefix: dict[str, object], streams: Sequence[tuple[str, Iterator[bytes]]]
) -> Iterator[bytes]:
    """``{...prefix, key: [rows], ...}`` with each key's rows streamed."""
    head = orjson.dumps(prefix)[:-1]
    for n, (key, rows) in enumerate(streams):
        yield head + (b"," if prefix or n else b"") + orjson.dumps(key) + b":["
        head = b""
        yield from rows
        yield b"]"
    yield b"}"


def npy_header(dtype: np.dtype, shape: Sequence[int], *, fortran_order: bool) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_2_0(
        buf,
        {
            "descr": np.lib.format.dtype_to_descr(dtype),
            "fortran_order": fortran_order,
            "shape": tuple(shape),
        },
    )
    return buf.getvalue()


def npy_columns(
    a: np.ndarray, cols: Sequence[int], rows: np.ndarray | None = None
) -> Iterator[bytes]:
    """``a[:, cols]`` (or ``a[rows][:, cols]``) as an .npy in Fortran order: each
    column is a contiguous run of the F-ordered memory map, so this copies
    nothing but the output (a gather per slab of ``rows`` when given)."""
    n = a.shape[0] if rows is None else rows.shape[0]
    yield npy_header(a.dtype, (n, len(cols)), fortran_order=True)
    step = ROWS * 16
    for j in cols:
        col = a[:, j]
        for i in range(0, n, step):
            part = col[i : i + step] if rows is None else col[np.asarray(rows[i : i + step])]
            yield np.ascontiguousarray(part).tobytes()


def npy_records(
    dtype: np.dtype, n_rows: int, slab: Callable[[int, int], np.ndarray]
) -> Iterator[bytes]:
    """A 1-d structured .npy of ``n_rows`` built slab by slab."""
    yield npy_header(dtype, (n_rows,), fortran_order=False)
    for i in range(0, n_rows, ROWS):
        yield slab(i, min(i + ROWS, n_rows)).tobytes()
