"""Scanner formats through their reference libraries (the optional ``scanners``
extra, imported only when such a file is read): LAS/LAZ with laspy, E57 with pye57."""

from __future__ import annotations

import os
import tempfile
from struct import error as struct_error
from struct import unpack_from as struct_unpack_from

import numpy as np

from ..errors import InvalidCloudError, UnsupportedFormatError
from .source import _check_declared, _Source

_SCANNERS_HINT = "install the scanner formats with: pip install 'hks-service[scanners]'"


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
