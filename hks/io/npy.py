"""NPY: a float array of shape (n, >= 3) or a structured array with x, y, z."""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from ..errors import InvalidCloudError
from .source import _check_declared, _Source, _truncated, _xyz_from_records

# NPY bodies above this are memory-mapped when read from a path (only xyz is copied)
_MMAP_BYTES = 32 * 1024 * 1024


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
