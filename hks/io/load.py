"""Reading a file: dispatch on the (sniffed) format, then cleaning (or a mesh)."""

from __future__ import annotations

import dataclasses
import os
from typing import Any, BinaryIO

import numpy as np

from ..cleaning import PointCloud, clean_points
from ..errors import InvalidCloudError, UnsupportedFormatError
from ..mesh import TriangleMesh
from .mesh import MESH_FORMATS, read_obj, read_off, read_stl
from .npy import _read_npy
from .pcd import _read_pcd
from .ply import _read_ply, _read_ply_faces
from .scanners import _read_e57, _read_las
from .sniff import SUPPORTED_FORMATS, sniff_format
from .source import _HEAD_BYTES, LoadedPoints, _Source
from .text import _read_text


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
    warn = list(loaded.warnings)
    if loaded.faces is not None:
        warn.append(
            f"the file is a mesh of {loaded.faces.shape[0]} triangles: these are its vertices; "
            "hks.read_mesh reads the triangles and hks.analyze_file analyses them"
        )
    return dataclasses.replace(cloud, format=loaded.format, warnings=(*warn, *cloud.warnings))


def read_mesh(
    path: str | os.PathLike[str] | BinaryIO,
    *,
    format: str | None = None,
    max_points: int | None = None,
) -> TriangleMesh:
    """Read a mesh file (STL, OBJ, OFF, or a PLY with faces) as it is (not welded).

    See :mod:`hks.io.mesh` for the formats and :func:`hks.mesh.clean_mesh` for
    welding; :func:`hks.pipeline.analyze_mesh` analyses it.

    Raises
    ------
    InvalidCloudError
        The file has no faces (a point cloud), or is not a valid mesh file.
    """
    loaded = load_file(path, format=format, max_points=max_points)
    if loaded.faces is None:
        raise InvalidCloudError(
            f"the {loaded.format.upper()} file has no faces: it is a point cloud, not a mesh"
        )
    return TriangleMesh(
        vertices=loaded.points,
        faces=loaded.faces,
        format=loaded.format,
        warnings=tuple(loaded.warnings),
    )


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
        faces = None
        if fmt == "ply":
            pts = _read_ply(src, max_points)
            faces = _read_ply_faces(src, pts.shape[0], max_points)
        elif fmt in MESH_FORMATS:
            reader = {"stl": read_stl, "obj": read_obj, "off": read_off}[fmt]
            pts, faces = reader(src, max_points)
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
    # an STL's rows are triangle corners, about six per vertex: its limit is on
    # the triangles (hks.io.mesh) and on the welded vertices (hks.mesh.clean_mesh)
    if max_points is not None and pts.shape[0] > max_points and fmt != "stl":
        raise InvalidCloudError(
            f"the file has {pts.shape[0]} points; the limit is {max_points}",
            n_points=int(pts.shape[0]),
            max_points=max_points,
        )
    return LoadedPoints(np.ascontiguousarray(pts, dtype=np.float64), fmt, warn, faces)
