"""Which format a file is in, from its first bytes and its name."""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import InvalidCloudError, UnsupportedFormatError
from .mesh import MESH_FORMATS, is_binary_stl, looks_like_ascii_stl, looks_like_obj, looks_like_off
from .scanners import _check_las_header
from .source import _first_content_line, _is_binary, _is_count, _preview
from .text import check_text_table

SUPPORTED_FORMATS = (
    "ply",
    "pcd",
    "xyz",
    "pts",
    "csv",
    "npy",
    "txt",
    "las",
    "laz",
    "e57",
    *MESH_FORMATS,
)
TEXT_FORMATS = ("xyz", "pts", "csv", "txt")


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
    (b"ISO-10303", "a STEP CAD file"),
)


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
        The bytes are another format (ZIP, STEP, ...) or unreadable binary.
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
    if looks_like_ascii_stl(head):
        return "stl"
    if looks_like_off(head):
        return "off"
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
    if ext == "stl" or (_is_binary(head) and is_binary_stl(head, None)):
        return "stl"  # binary STL has no magic; the reader checks 84 + 50 n == size
    if ext in ("ply", "pcd", "npy", "las", "laz", "e57", "off"):
        expected = {
            "off": "the line 'OFF'",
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
    text = head.decode("utf-8", errors="replace")
    if ext == "obj" or looks_like_obj(text):
        return "obj"
    first = _first_content_line(text)
    tokens = first.replace(",", " ").split()
    check_text_table(head)  # prose, two columns, a file name: not a cloud (detected="text")
    if ext in TEXT_FORMATS:
        return ext
    if "," in first:
        return "csv"
    if len(tokens) == 1 and _is_count(tokens[0]):
        return "pts"
    return "xyz"


def _las_or_laz(head: bytes, ext: str | None) -> str:
    """LAS 1.x public header: the point data format id is byte 104; LAZ sets its bit 7."""
    _check_las_header(head)
    return "laz" if head[104] & 0x80 else "las"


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
