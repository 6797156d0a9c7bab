"""Mesh readers: STL (binary and ASCII), Wavefront OBJ, OFF, and the faces of a PLY.

Like the point-cloud readers of :mod:`hks.io` (:mod:`.sniff` knows the formats,
:mod:`.load` calls these), they are numpy and pure Python, check every count a header declares
against the file's size before allocating, and refuse bad files with an
:class:`~hks.errors.InvalidCloudError` sentence that names the problem.

``max_points`` bounds the vertices (for STL, which stores every triangle's
corners, the corners over 3, before welding) and the faces at
``FACES_PER_VERTEX`` times as many: a closed triangle mesh has about two faces a
vertex.

* Binary STL has no magic: an 80-byte header, a little-endian uint32 triangle
  count n, then n records of 50 bytes; the file must be exactly 84 + 50 n bytes
  (that is also how one is told from an ASCII STL whose header starts with
  ``solid``).
* ASCII STL: ``solid``, then ``facet normal`` / ``outer loop`` / three ``vertex x y z``
  / ``endloop`` / ``endfacet``, ``endsolid``.
* OBJ: ``v x y z [w]`` and ``f i j k ...`` with ``i``, ``i/t``, ``i//n`` or ``i/t/n``
  tokens, 1-based, negative indices counting back from the last vertex so far;
  polygons are fan-triangulated; ``vt``, ``vn``, groups, materials, lines and
  points are ignored.
* OFF (also COFF/NOFF/CNOFF): the counts line ``nv nf ne``, nv vertex lines
  (extra columns such as colours ignored), nf face lines ``k i1 .. ik``.
* PLY: the ``face`` element's ``vertex_indices`` (or ``vertex_index``) list,
  ASCII or binary, after the vertex element that :mod:`hks.io` reads.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InvalidCloudError
from .ply import _PLY_TYPES

if TYPE_CHECKING:
    from .source import _Source

MESH_FORMATS = ("stl", "obj", "off")
FACES_PER_VERTEX = 4
_STL_HEADER = 84
_STL_RECORD = 50
_STL_DTYPE = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attribute", "<u2")])
_NUM = r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|[+-]?(?:nan|inf)"


def _check_vertices(n: int, max_points: int | None, what: str = "vertices") -> None:
    if max_points is not None and n > max_points:
        raise InvalidCloudError(
            f"the file declares {n} {what}; the limit is {max_points}",
            n_points=n,
            max_points=max_points,
        )


def _check_faces(n: int, max_points: int | None) -> None:
    if max_points is not None and n > FACES_PER_VERTEX * max_points:
        raise InvalidCloudError(
            f"the file declares {n} faces; the limit is {FACES_PER_VERTEX * max_points} "
            f"({FACES_PER_VERTEX} per point of the point limit {max_points})",
            n_faces=n,
            max_points=max_points,
        )


# --------------------------------------------------------------------------- sniffing


def is_binary_stl(head: bytes, size: int | None) -> bool:
    """An 80-byte header and a triangle count that fits the size (or looks sane)."""
    if len(head) < _STL_HEADER:
        return False
    n = int.from_bytes(head[80:84], "little")
    if size is not None:
        return _STL_HEADER + _STL_RECORD * n == size
    if n == 0 or len(head) < _STL_HEADER + _STL_RECORD:
        return False
    # no size known (the first bytes of an upload): the first record must be
    # twelve finite floats with a unit (or zero) normal
    rec = np.frombuffer(head, dtype=_STL_DTYPE, count=1, offset=_STL_HEADER)[0]
    vals = np.concatenate([rec["normal"], rec["corners"].ravel()]).astype(np.float64)
    if not np.all(np.isfinite(vals)) or np.abs(vals).max() > 1e12:
        return False
    norm = float(np.linalg.norm(vals[:3]))
    return norm < 1e-6 or abs(norm - 1.0) < 1e-2


def looks_like_ascii_stl(head: bytes) -> bool:
    s = head.lstrip()
    if s[:5].lower() != b"solid":
        return False
    body = s[:4096].lower()
    return b"facet" in body or b"endsolid" in body


def looks_like_off(head: bytes) -> bool:
    first = head.lstrip().split(maxsplit=1)[:1]
    return bool(first) and re.fullmatch(rb"(ST)?C?N?4?OFF(\d*)", first[0]) is not None


def looks_like_obj(text: str) -> bool:
    """At least one ``v x y z`` line among the first content lines, no other data."""
    seen_v = False
    for raw in text.splitlines()[:200]:
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        key = line.split(None, 1)[0]
        if key == "v":
            seen_v = True
        elif key not in _OBJ_KEYWORDS:
            return False
    return seen_v


_OBJ_KEYWORDS = {
    "v",
    "vt",
    "vn",
    "vp",
    "f",
    "l",
    "p",
    "o",
    "g",
    "s",
    "mtllib",
    "usemtl",
    "cstype",
    "deg",
    "curv",
    "surf",
    "parm",
    "end",
}


# --------------------------------------------------------------------------- STL


def read_stl(src: _Source, max_points: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Corners (3 per facet, unwelded) and faces of a binary or ASCII STL."""
    head = src.read_at(0, 4096)
    if is_binary_stl(head, src.size):
        return _read_stl_binary(src, max_points)
    if looks_like_ascii_stl(head):
        return _read_stl_ascii(src, max_points)
    if len(head) >= _STL_HEADER:
        n = int.from_bytes(head[80:84], "little")
        raise InvalidCloudError(
            f"not a valid STL file: as binary STL its header declares {n} triangles, "
            f"which needs {_STL_HEADER + _STL_RECORD * n} bytes, but the file has "
            f"{src.size}; and it does not start with 'solid' and facets as ASCII STL does",
            declared=n,
            size=src.size,
        )
    raise InvalidCloudError(
        f"not a valid STL file: {src.size} bytes is shorter than a binary STL header "
        "(84 bytes) and it is not ASCII STL"
    )


def _read_stl_binary(src: _Source, max_points: int | None) -> tuple[np.ndarray, np.ndarray]:
    n = int.from_bytes(src.read_at(80, 4), "little")
    _check_vertices(n, max_points, "triangles")  # at least n/2 vertices once welded
    data = src.read_at(_STL_HEADER, _STL_RECORD * n)
    if len(data) != _STL_RECORD * n:  # the stream shrank under us
        raise InvalidCloudError(
            f"truncated: binary STL declares {n} triangles, the file has {len(data)} "
            "bytes of records"
        )
    rec = np.frombuffer(data, dtype=_STL_DTYPE, count=n)
    corners = rec["corners"].reshape(-1, 3).astype(np.float64)
    return corners, np.arange(3 * n, dtype=np.int64).reshape(n, 3)


_STL_VERTEX = re.compile(rb"(?im)^[ \t]*vertex[ \t]+(\S+)[ \t]+(\S+)[ \t]+(\S+)[ \t]*\r?$")
_STL_FACET = re.compile(rb"(?im)^[ \t]*facet\b")
_STL_ENDLOOP = re.compile(rb"(?im)^[ \t]*endloop\b")


def _read_stl_ascii(src: _Source, max_points: int | None) -> tuple[np.ndarray, np.ndarray]:
    data = src.read_at(0)
    if b"\x00" in data:
        raise InvalidCloudError(
            "the file starts like ASCII STL ('solid') but contains binary data, and its size "
            "does not fit a binary STL either (84 + 50 bytes a triangle)"
        )
    n_facets = len(_STL_FACET.findall(data))
    _check_vertices(n_facets, max_points, "triangles")
    matches = _STL_VERTEX.findall(data)
    if len(matches) != 3 * n_facets:
        # find the first facet whose loop does not have exactly three vertices
        lineno = _first_bad_facet(data)
        raise InvalidCloudError(
            f"ASCII STL: {n_facets} facets but {len(matches)} vertex lines "
            f"(3 per facet expected){f'; see the facet at line {lineno}' if lineno else ''}",
            facets=n_facets,
            vertices=len(matches),
        )
    if n_facets == 0:
        raise InvalidCloudError("ASCII STL without any facet")
    num = re.compile(_NUM.encode(), re.IGNORECASE)
    flat = [t for m in matches for t in m]
    bad = next((t for t in flat if num.fullmatch(t) is None), None)
    if bad is not None:
        at = data.find(bad)
        line = data.count(b"\n", 0, at) + 1
        raise InvalidCloudError(
            f"ASCII STL line {line}: {bad.decode('ascii', 'replace')[:40]!r} is not a number",
            line=line,
        )
    corners = np.array(flat, dtype=np.float64).reshape(-1, 3)
    return corners, np.arange(corners.shape[0], dtype=np.int64).reshape(-1, 3)


def _first_bad_facet(data: bytes) -> int | None:
    count = 0
    start_line = None
    for lineno, raw in enumerate(data.splitlines(), start=1):
        tok = raw.strip().lower().split()
        if not tok:
            continue
        if tok[0] == b"facet":
            count, start_line = 0, lineno
        elif tok[0] == b"vertex":
            count += 1
        elif tok[0] == b"endfacet" and count != 3:
            return start_line or lineno
    return start_line if count not in (0, 3) else None


# --------------------------------------------------------------------------- OBJ


def read_obj(src: _Source, max_points: int | None) -> tuple[np.ndarray, np.ndarray]:
    data = src.read_at(0)
    if b"\x00" in data[:8192]:
        raise InvalidCloudError("the OBJ file contains binary data")
    # bound the allocations from a cheap count before parsing
    n_v = len(re.findall(rb"(?m)^[ \t]*v[ \t]", data))
    n_f = len(re.findall(rb"(?m)^[ \t]*f[ \t]", data))
    _check_vertices(n_v, max_points)
    _check_faces(n_f, max_points)
    text = data.decode("utf-8", errors="replace")
    verts: list[list[float]] = []
    tris: list[tuple[int, int, int]] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0]
        tok = line.split()
        if not tok:
            continue
        key = tok[0]
        if key == "v":
            try:
                xyz = [float(t) for t in tok[1:4]]
            except ValueError:
                xyz = []
            if len(xyz) != 3:
                raise InvalidCloudError(
                    f"OBJ line {lineno}: expected 'v x y z', got {raw.strip()[:80]!r}", line=lineno
                )
            verts.append(xyz)
        elif key == "f":
            idx = []
            for t in tok[1:]:
                head = t.split("/", 1)[0]
                try:
                    i = int(head)
                except ValueError:
                    raise InvalidCloudError(
                        f"OBJ line {lineno}: {t!r} is not a vertex index", line=lineno
                    ) from None
                if i == 0 or i > len(verts) or -i > len(verts):
                    raise InvalidCloudError(
                        f"OBJ line {lineno}: vertex index {i} is out of range "
                        f"({len(verts)} vertices so far; indices are 1-based, negative "
                        "ones count back from the last)",
                        line=lineno,
                    )
                idx.append(i - 1 if i > 0 else len(verts) + i)
            if len(idx) < 3:
                raise InvalidCloudError(
                    f"OBJ line {lineno}: a face needs at least 3 vertices, got {len(idx)}",
                    line=lineno,
                )
            tris.extend((idx[0], idx[j], idx[j + 1]) for j in range(1, len(idx) - 1))
    if not verts:
        raise InvalidCloudError("the OBJ file has no 'v' vertex lines")
    if not tris:
        raise InvalidCloudError("the OBJ file has no 'f' face lines (a mesh needs faces)")
    return np.array(verts, dtype=np.float64), np.array(tris, dtype=np.int64)


# --------------------------------------------------------------------------- OFF


def read_off(src: _Source, max_points: int | None) -> tuple[np.ndarray, np.ndarray]:
    data = src.read_at(0)
    if b"\x00" in data[:8192]:
        raise InvalidCloudError("binary OFF files are not supported; write it as ASCII OFF")
    text = data.decode("utf-8", errors="replace")
    lines = [
        (n, body)
        for n, raw in enumerate(text.splitlines(), start=1)
        if (body := raw.split("#", 1)[0].strip())
    ]
    if not lines or not looks_like_off(lines[0][1].encode()):
        raise InvalidCloudError("not an OFF file: it does not start with 'OFF'")
    first = lines[0][1].split()
    rest = first[1:]
    pos = 1
    if not rest:
        if len(lines) < 2:
            raise InvalidCloudError("the OFF file has no counts line 'nv nf ne'")
        rest, pos = lines[1][1].split(), 2
    try:
        nv, nf = int(rest[0]), int(rest[1])
    except (ValueError, IndexError):
        raise InvalidCloudError(
            f"OFF line {lines[pos - 1][0]}: expected the counts 'nv nf ne', got "
            f"{' '.join(rest)[:80]!r}"
        ) from None
    if nv < 0 or nf < 0:
        raise InvalidCloudError("the OFF counts must not be negative")
    _check_vertices(nv, max_points)
    _check_faces(nf, max_points)
    if pos + nv + nf > len(lines):
        raise InvalidCloudError(
            f"truncated: the OFF header declares {nv} vertices and {nf} faces, the file "
            f"has only {len(lines) - pos} data lines",
            declared=nv + nf,
            found=len(lines) - pos,
        )
    verts = np.empty((nv, 3))
    for i in range(nv):
        lineno, body = lines[pos + i]
        cols = body.split()
        try:
            verts[i] = [float(t) for t in cols[:3]]
        except ValueError:
            raise InvalidCloudError(
                f"OFF line {lineno}: expected 'x y z', got {body[:80]!r}", line=lineno
            ) from None
    tris: list[tuple[int, int, int]] = []
    for i in range(nf):
        lineno, body = lines[pos + nv + i]
        parts = body.split()
        try:  # colours may follow the indices
            k = int(parts[0])
            idx = [int(t) for t in parts[1 : 1 + k]]
        except (ValueError, IndexError):
            raise InvalidCloudError(
                f"OFF line {lineno}: expected 'k i1 ... ik', got {body[:80]!r}", line=lineno
            ) from None
        if k < 3 or len(idx) != k:
            raise InvalidCloudError(
                f"OFF line {lineno}: a face needs a count k >= 3 and k indices, got {body[:80]!r}",
                line=lineno,
            )
        if min(idx) < 0 or max(idx) >= nv:
            raise InvalidCloudError(
                f"OFF line {lineno}: vertex index out of range (0 to {nv - 1})", line=lineno
            )
        tris.extend((idx[0], idx[j], idx[j + 1]) for j in range(1, k - 1))
    if not tris:
        raise InvalidCloudError("the OFF file has no faces (a mesh needs faces)")
    return verts, np.array(tris, dtype=np.int64)


# --------------------------------------------------------------------------- PLY faces

#: the integer types of a PLY list property (its count and its indices)
_PLY_INT = {name: code for name, code in _PLY_TYPES.items() if code[0] in "iu"}


def read_ply_faces(
    src: _Source,
    header_lines: list[str],
    body_start: int,
    fmt: str,
    element_sizes: list[tuple[str, int, int | None]],
    n_vertices: int,
    max_points: int | None,
) -> np.ndarray | None:
    """Triangles of a PLY's ``face`` element, or None when it has none.

    ``element_sizes`` lists ``(name, count, bytes per element or None)`` in file
    order (None: the element has list properties, so its size varies); for an
    ASCII file the byte sizes are unused.
    """
    names = [e[0] for e in element_sizes]
    if "face" not in names:
        return None
    fi = names.index("face")
    n_faces = element_sizes[fi][1]
    if n_faces == 0:
        return None
    _check_faces(n_faces, max_points)
    props = _face_props(header_lines)
    lists = [p for p in props if p[0] == "list"]
    if len(lists) != 1 or lists[0][3] not in ("vertex_indices", "vertex_index"):
        raise InvalidCloudError(
            "the PLY face element must have one list property vertex_indices "
            f"(it has: {', '.join(p[3] for p in props) or 'none'})"
        )
    if fmt == "ascii":
        return _ply_faces_ascii(src, body_start, element_sizes, fi, props, n_vertices)
    order = "<" if fmt == "binary_little_endian" else ">"
    offset = body_start
    for name, count, size in element_sizes[:fi]:
        if size is None:
            raise InvalidCloudError(
                f"the PLY element {name!r} comes before 'face' and has list properties, "
                "which is not supported in a binary file"
            )
        offset += count * size
    data = src.read_at(offset, src.size - offset)
    return _ply_faces_binary(data, order, props, n_faces, n_vertices)


def _face_props(header_lines: list[str]) -> list[tuple[str, str, str, str]]:
    """(kind, count type, value type, name) of the face element's properties."""
    out: list[tuple[str, str, str, str]] = []
    inside = False
    for raw in header_lines:
        tok = raw.split()
        if not tok:
            continue
        if tok[0] == "element":
            inside = len(tok) > 1 and tok[1] == "face"
        elif tok[0] == "property" and inside:
            if tok[1] == "list" and len(tok) == 5:
                if tok[2] not in _PLY_INT or tok[3] not in _PLY_INT:
                    raise InvalidCloudError(
                        f"the PLY face list has non-integer types ({tok[2]}, {tok[3]})"
                    )
                out.append(("list", _PLY_INT[tok[2]], _PLY_INT[tok[3]], tok[4]))
            elif len(tok) == 3:
                out.append(("scalar", "", tok[1], tok[2]))
    return out


_PLY_SCALAR_SIZE = {
    "char": 1,
    "int8": 1,
    "uchar": 1,
    "uint8": 1,
    "short": 2,
    "int16": 2,
    "ushort": 2,
    "uint16": 2,
    "int": 4,
    "int32": 4,
    "uint": 4,
    "uint32": 4,
    "float": 4,
    "float32": 4,
    "double": 8,
    "float64": 8,
}


def _ply_faces_binary(
    data: bytes,
    order: str,
    props: list[tuple[str, str, str, str]],
    n_faces: int,
    n_vertices: int,
) -> np.ndarray:
    li = next(i for i, p in enumerate(props) if p[0] == "list")
    _, ctype, itype, _ = props[li]
    before = sum(_PLY_SCALAR_SIZE[p[2]] for p in props[:li])
    after = sum(_PLY_SCALAR_SIZE[p[2]] for p in props[li + 1 :])
    cs, isz = np.dtype(ctype).itemsize, np.dtype(itype).itemsize
    # fast path: every face a triangle (fixed-size records); checked, not assumed
    tri = before + cs + 3 * isz + after
    if n_faces * tri <= len(data):
        rec = np.dtype(
            {
                "names": ["k", "idx"],
                "formats": [order + ctype, (order + itype, (3,))],
                "offsets": [before, before + cs],
                "itemsize": tri,
            }
        )
        r = np.frombuffer(data, dtype=rec, count=n_faces)
        if np.all(r["k"] == 3):
            return _check_indices(r["idx"].astype(np.int64), n_vertices, "PLY")
    # general path: walk the records, bounds-checked against the data
    ct, it = np.dtype(order + ctype), np.dtype(order + itype)
    tris: list[tuple[int, int, int]] = []
    pos = 0
    for f in range(n_faces):
        pos += before
        if pos + cs > len(data):
            raise InvalidCloudError(
                f"truncated: the PLY declares {n_faces} faces, the data ends in face {f}"
            )
        k = int(np.frombuffer(data, dtype=ct, count=1, offset=pos)[0])
        pos += cs
        if k < 3 or pos + k * isz > len(data):
            raise InvalidCloudError(
                f"PLY face {f}: {k} vertex indices "
                + ("(a face needs 3)" if k < 3 else "run past the end of the file")
            )
        idx = np.frombuffer(data, dtype=it, count=k, offset=pos).astype(np.int64)
        pos += k * isz + after
        tris.extend((int(idx[0]), int(idx[j]), int(idx[j + 1])) for j in range(1, k - 1))
    return _check_indices(np.array(tris, dtype=np.int64).reshape(-1, 3), n_vertices, "PLY")


def _ply_faces_ascii(
    src: _Source,
    body_start: int,
    element_sizes: list[tuple[str, int, int | None]],
    fi: int,
    props: list[tuple[str, str, str, str]],
    n_vertices: int,
) -> np.ndarray:
    skip = sum(e[1] for e in element_sizes[:fi])
    n_faces = element_sizes[fi][1]
    li = next(i for i, p in enumerate(props) if p[0] == "list")
    text = src.read_at(body_start).decode("ascii", errors="replace")
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if len(lines) < skip + n_faces:
        raise InvalidCloudError(
            f"truncated: the PLY declares {n_faces} faces, the file has "
            f"{max(len(lines) - skip, 0)} face lines"
        )
    tris: list[tuple[int, int, int]] = []
    for f in range(n_faces):
        tok = lines[skip + f].split()
        try:
            k = int(tok[li])
            idx = [int(t) for t in tok[li + 1 : li + 1 + k]]
        except (ValueError, IndexError):
            raise InvalidCloudError(
                f"PLY face {f}: expected 'k i1 ... ik', got {lines[skip + f][:80]!r}"
            ) from None
        if k < 3 or len(idx) != k:
            raise InvalidCloudError(f"PLY face {f}: a face needs k >= 3 and k indices")
        tris.extend((idx[0], idx[j], idx[j + 1]) for j in range(1, k - 1))
    return _check_indices(np.array(tris, dtype=np.int64).reshape(-1, 3), n_vertices, "PLY")


def _check_indices(faces: np.ndarray, n_vertices: int, what: str) -> np.ndarray:
    if faces.size and (faces.min() < 0 or faces.max() >= n_vertices):
        bad = int(faces.max()) if faces.max() >= n_vertices else int(faces.min())
        raise InvalidCloudError(
            f"a {what} face refers to vertex {bad}; the file has {n_vertices} vertices "
            f"(0 to {n_vertices - 1})"
        )
    return faces
