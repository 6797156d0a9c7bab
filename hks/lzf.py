"""LZF decompression (the codec of PCL's ``binary_compressed`` PCD), bounds-checked.

Open3D's decoder trusted the sizes a file declares and read past its buffers
(a header of 200,000 points with an 8-byte body returned the worker's heap as
coordinates).  This decoder writes into an output of exactly the size the
caller expects and checks every literal run and back reference against both
the input and the output, so a lying or corrupt file is an error, never a read
out of bounds.  numba compiles the byte loop (~150 MB/s).

Format (liblzf): a control byte ``c``; ``c < 32``: ``c + 1`` literal bytes
follow; else a back reference of length ``(c >> 5) + 2`` (``7`` means: add the
next byte) at distance ``((c & 31) << 8) + next byte + 1`` before the output
position.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# error codes of _decode (negative: the position is not meaningful)
_E_INPUT = -1  # a run or reference goes past the end of the compressed data
_E_OUTPUT = -2  # the data decodes to more bytes than expected
_E_REF = -3  # a back reference before the start of the output

_MESSAGES = {
    _E_INPUT: "the compressed data ends inside a run",
    _E_OUTPUT: "the data decompresses to more bytes than the header declares",
    _E_REF: "a back reference points before the start of the data",
}


class LZFError(ValueError):
    """Corrupt or lying LZF data."""


@njit(cache=True)
def _decode(src: np.ndarray, dst: np.ndarray) -> int:
    ip, op = 0, 0
    n_in, n_out = src.shape[0], dst.shape[0]
    while ip < n_in:
        ctrl = int(src[ip])
        ip += 1
        if ctrl < 32:
            length = ctrl + 1
            if ip + length > n_in:
                return _E_INPUT
            if op + length > n_out:
                return _E_OUTPUT
            for k in range(length):
                dst[op + k] = src[ip + k]
            ip += length
            op += length
        else:
            length = ctrl >> 5
            back = (ctrl & 0x1F) << 8
            if length == 7:
                if ip >= n_in:
                    return _E_INPUT
                length += int(src[ip])
                ip += 1
            if ip >= n_in:
                return _E_INPUT
            back += int(src[ip]) + 1
            ip += 1
            length += 2
            ref = op - back
            if ref < 0:
                return _E_REF
            if op + length > n_out:
                return _E_OUTPUT
            for k in range(length):  # may overlap its own output: byte by byte
                dst[op + k] = dst[ref + k]
            op += length
    return op


def decompress(data: bytes | np.ndarray, expected_size: int) -> np.ndarray:
    """``data`` decompressed into exactly ``expected_size`` bytes (uint8 array).

    Raises :class:`LZFError` if the data is corrupt or decodes to another size.
    """
    src = np.frombuffer(data, dtype=np.uint8) if isinstance(data, bytes) else data
    dst = np.empty(expected_size, dtype=np.uint8)
    got = int(_decode(src, dst))
    if got < 0:
        raise LZFError(_MESSAGES[got])
    if got != expected_size:
        raise LZFError(f"the data decompresses to {got} bytes, the header declares {expected_size}")
    return dst


def compress(data: bytes) -> bytes:
    """A valid LZF stream of ``data`` made of literal runs only (for tests and writers
    that need the format, not the ratio)."""
    out = bytearray()
    for i in range(0, len(data), 32):
        chunk = data[i : i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)
