"""Readers: round trips for every format, and refusals of broken or hostile files."""

from __future__ import annotations

import ast
import io
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

import hks.io as hio
from hks.errors import DegenerateGeometryError, InvalidCloudError, UnsupportedFormatError
from hks.io import (
    SUPPORTED_FORMATS,
    load_points,
    read_point_cloud,
    sniff_format,
    write_ply,
)


@pytest.fixture
def pts() -> np.ndarray:
    """200 float64 points with a scanner-like offset (every bit matters in round trips)."""
    rng = np.random.default_rng(12345)
    return rng.normal(size=(200, 3)) * [3.0, 2.0, 1.0] + [4.5e5, 5.2e6, 310.0]


def _write_pcd(
    path: Path,
    points: np.ndarray,
    *,
    data: str = "ascii",
    extra: bool = True,
    points_line: int | None = None,
) -> None:
    """A PCL-style PCD: x y z, then an intensity, a 4-count field and two '_' pads."""
    n = len(points)
    rng = np.random.default_rng(0)
    if extra:
        fields = ["x", "y", "z", "intensity", "hist", "_", "_"]
        sizes = [8, 8, 8, 4, 2, 1, 1]
        types = ["F", "F", "F", "F", "U", "U", "U"]
        counts = [1, 1, 1, 1, 4, 1, 1]
    else:
        fields, sizes, types, counts = ["x", "y", "z"], [8] * 3, ["F"] * 3, [1] * 3
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\n"
        f"TYPE {' '.join(types)}\nCOUNT {' '.join(map(str, counts))}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {n if points_line is None else points_line}\nDATA {data}\n"
    )
    intensity = rng.random(n).astype(np.float32)
    hist = rng.integers(0, 60000, size=(n, 4)).astype(np.uint16)
    if data == "ascii":
        lines = []
        for i, p in enumerate(points):
            row = [repr(float(v)) for v in p]
            if extra:
                row += [repr(float(intensity[i]))] + [str(v) for v in hist[i]] + ["0", "0"]
            lines.append(" ".join(row))
        path.write_bytes(header.encode() + ("\n".join(lines) + "\n").encode())
    else:
        if extra:
            dt = np.dtype(
                [
                    ("x", "<f8"),
                    ("y", "<f8"),
                    ("z", "<f8"),
                    ("i", "<f4"),
                    ("h", "<u2", (4,)),
                    ("p1", "u1"),
                    ("p2", "u1"),
                ]
            )
        else:
            dt = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
        rec = np.zeros(n, dtype=dt)
        rec["x"], rec["y"], rec["z"] = points.T
        if extra:
            rec["i"], rec["h"] = intensity, hist
        path.write_bytes(header.encode() + rec.tobytes())


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize(("binary", "big_endian"), [(False, False), (True, False), (True, True)])
def test_ply_round_trip_is_exact(tmp_path, pts, binary, big_endian):
    path = tmp_path / "part.ply"
    rng = np.random.default_rng(1)
    fields = {
        "intensity": rng.random(len(pts)).astype(np.float32),
        "red": rng.integers(0, 256, len(pts)).astype(np.uint8),
        "label": rng.integers(-5, 5, len(pts)).astype(np.int16),
    }
    write_ply(path, pts, binary=binary, fields=fields, big_endian=big_endian)
    head = path.read_bytes()[:60]
    expected = (
        (b"binary_big_endian" if big_endian else b"binary_little_endian") if binary else b"ascii"
    )
    assert expected in head
    got = load_points(path)
    assert got.dtype == np.float64 and got.shape == pts.shape
    np.testing.assert_array_equal(got, pts)


def test_ply_float32_coordinates(tmp_path, pts):
    small = (pts - pts.mean(axis=0)).astype(np.float32)
    path = tmp_path / "f32.ply"
    write_ply(path, small)
    assert b"property float x" in path.read_bytes()[:200]
    np.testing.assert_array_equal(load_points(path), small.astype(np.float64))


def test_ply_from_file_object_and_non_seekable_stream(pts):
    buf = io.BytesIO()
    write_ply(buf, pts)
    np.testing.assert_array_equal(load_points(io.BytesIO(buf.getvalue())), pts)

    class Stream(io.RawIOBase):
        def __init__(self, data: bytes) -> None:
            self._b = io.BytesIO(data)

        def readable(self) -> bool:
            return True

        def seekable(self) -> bool:
            return False

        def read(self, n: int = -1) -> bytes:
            return self._b.read(n)

    np.testing.assert_array_equal(load_points(Stream(buf.getvalue())), pts)


def _ply_with_faces(points: np.ndarray, fmt: str, before: str = "") -> bytes:
    """A PLY with (optionally) an element before 'vertex' and a face list element after."""
    n = len(points)
    faces = np.array([[0, 1, 2], [1, 2, 3]], dtype=np.int32)
    header = (
        f"ply\nformat {fmt} 1.0\ncomment made by a test\n{before}"
        f"element vertex {n}\nproperty double x\nproperty double y\nproperty double z\n"
        "property uchar alpha\nelement face 2\nproperty list uchar int vertex_indices\n"
        "end_header\n"
    )
    if fmt == "ascii":
        pre = ""
        if "element camera 2" in before:
            pre = "1.5 2\n-3 4\n"
        if "element meta 3" in before:
            pre = "2 7 8\n1 9\n0\n"
        body = pre + "".join(f"{p[0]!r} {p[1]!r} {p[2]!r} 255\n" for p in points.tolist())
        body += "".join("3 " + " ".join(map(str, f)) + "\n" for f in faces)
        return header.encode() + body.encode()
    order = "<" if fmt == "binary_little_endian" else ">"
    pre = b""
    if "element camera 2" in before:
        cam = np.array([(1.5, 2), (-3.0, 4)], dtype=[("a", order + "f4"), ("b", order + "i2")])
        pre = cam.tobytes()
    vdt = np.dtype([("x", order + "f8"), ("y", order + "f8"), ("z", order + "f8"), ("alpha", "u1")])
    rec = np.zeros(n, dtype=vdt)
    rec["x"], rec["y"], rec["z"] = points.T
    rec["alpha"] = 255
    body = b"".join(np.uint8(3).tobytes() + f.astype(order + "i4").tobytes() for f in faces)
    return header.encode() + pre + rec.tobytes() + body


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_skips_elements_around_vertex(tmp_path, pts, fmt):
    before = "element camera 2\nproperty float a\nproperty short b\n"
    path = tmp_path / "mesh.ply"
    path.write_bytes(_ply_with_faces(pts, fmt, before))
    np.testing.assert_array_equal(load_points(path), pts)


def test_ply_ascii_skips_list_element_before_vertex(tmp_path, pts):
    before = "element meta 3\nproperty list uchar int v\n"
    path = tmp_path / "m.ply"
    path.write_bytes(_ply_with_faces(pts, "ascii", before))
    np.testing.assert_array_equal(load_points(path), pts)


def test_ply_binary_list_element_before_vertex_is_refused(tmp_path, pts):
    before = "element meta 1\nproperty list uchar int v\n"
    data = _ply_with_faces(pts, "binary_little_endian", before)
    path = tmp_path / "m.ply"
    path.write_bytes(data)
    with pytest.raises(InvalidCloudError, match=r"'meta' comes before 'vertex'.*list"):
        load_points(path)


@pytest.mark.parametrize("data", ["ascii", "binary"])
def test_pcd_round_trip(tmp_path, pts, data):
    path = tmp_path / "scan.pcd"
    _write_pcd(path, pts, data=data)
    assert sniff_format(path.read_bytes()[:256]) == "pcd"
    np.testing.assert_array_equal(load_points(path), pts)
    cloud = read_point_cloud(path)
    assert cloud.format == "pcd" and cloud.n_input == len(pts)


def test_pcd_written_by_open3d_including_binary_compressed(tmp_path, pts):
    import open3d as o3d

    small = pts - pts.mean(axis=0)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(small))
    for name, kwargs in [
        ("a.pcd", {"write_ascii": True}),
        ("b.pcd", {}),
        ("c.pcd", {"compressed": True}),
    ]:
        path = tmp_path / name
        assert o3d.io.write_point_cloud(str(path), pcd, **kwargs)
        got = load_points(path)
        # open3d stores PCD coordinates as float32 or float64 depending on version
        np.testing.assert_allclose(got, small, rtol=0, atol=1e-5 * np.abs(small).max())
    assert b"binary_compressed" in (tmp_path / "c.pcd").read_bytes()[:400]
    with (tmp_path / "c.pcd").open("rb") as f:  # file objects go through a temporary file
        assert load_points(f).shape == small.shape


def test_ply_written_by_open3d(tmp_path, pts):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.normals = o3d.utility.Vector3dVector(np.ones_like(pts))
    for ascii_, rtol in ((True, 1e-5), (False, 0)):  # open3d writes ASCII with 6 digits
        path = tmp_path / f"o3d_{ascii_}.ply"
        assert o3d.io.write_point_cloud(str(path), pcd, write_ascii=ascii_)
        np.testing.assert_allclose(load_points(path), pts, rtol=rtol)


def test_xyz_with_comments_blank_lines_and_extra_columns(tmp_path, pts):
    lines = ["# exported by a scanner", ""]
    lines += [f"{p[0]!r} {p[1]!r}\t{p[2]!r} 0.5 12 # inline" for p in pts.tolist()]
    lines.insert(50, "")
    lines.insert(80, "   # comment in the middle")
    path = tmp_path / "s.xyz"
    path.write_text("\n".join(lines) + "\n")
    np.testing.assert_array_equal(load_points(path), pts)
    assert read_point_cloud(path).format == "xyz"


def test_pts_with_count_line(tmp_path, pts):
    body = "".join(f"{p[0]!r} {p[1]!r} {p[2]!r} -1200 10 20 30\n" for p in pts.tolist())
    path = tmp_path / "s.pts"
    path.write_text(f"{len(pts)}\n{body}")
    np.testing.assert_array_equal(load_points(path), pts)
    assert sniff_format(path.read_bytes()[:100]) == "pts"  # sniffed without the extension


def test_pts_count_mismatch_warns_and_max_points_uses_the_count(tmp_path, pts):
    body = "".join(f"{p[0]!r} {p[1]!r} {p[2]!r}\n" for p in pts.tolist())
    path = tmp_path / "s.pts"
    path.write_text(f"{len(pts) + 5}\n{body}")
    cloud = read_point_cloud(path)
    assert any(
        f"declares {len(pts) + 5} points but the file has {len(pts)}" in w for w in cloud.warnings
    )
    path.write_text(f"1000000000\n{body}")
    with pytest.raises(InvalidCloudError, match=r"declares 1000000000 points; the limit is 500"):
        load_points(path, max_points=500)


def test_pts_with_several_scans(tmp_path, pts):
    a, b = pts[:120], pts[120:]
    text = f"{len(a)}\n" + "".join(f"{p[0]!r} {p[1]!r} {p[2]!r} 5\n" for p in a.tolist())
    text += f"{len(b)}\n" + "".join(f"{p[0]!r} {p[1]!r} {p[2]!r} 5\n" for p in b.tolist())
    path = tmp_path / "two.pts"
    path.write_text(text)
    np.testing.assert_array_equal(load_points(path), pts)
    assert read_point_cloud(path).warnings == ()


@pytest.mark.parametrize(
    ("header", "columns"),
    [
        ("X,Y,Z,intensity", "xyzi"),
        ("//X,Y,Z,Intensity", "xyzi"),
        ('"id","z","x","y"', "izxy"),  # named columns win over position
        (None, "xyzi"),
    ],
)
def test_csv_with_and_without_header(tmp_path, pts, header, columns):
    rng = np.random.default_rng(3)
    by_name = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "i": rng.random(len(pts))}
    table = np.column_stack([by_name[c] for c in columns])
    rows = [", ".join(repr(float(v)) for v in row) for row in table]
    text = ("" if header is None else header + "\n") + "\n".join(rows) + "\n"
    path = tmp_path / "s.csv"
    path.write_text(text)
    np.testing.assert_array_equal(load_points(path), pts)


def test_txt_tab_separated_and_sniffed_as_xyz(tmp_path, pts):
    text = "".join(f"{p[0]!r}\t{p[1]!r}\t{p[2]!r}\r\n" for p in pts.tolist())
    path = tmp_path / "s.txt"
    path.write_text(text)
    np.testing.assert_array_equal(load_points(path), pts)
    assert sniff_format(text.encode()[:200]) == "xyz"
    assert read_point_cloud(path).format == "txt"


@pytest.mark.parametrize("kind", ["f8", "f4_wide", "structured", "fortran", "mmap"])
def test_npy_variants(tmp_path, pts, kind, monkeypatch):
    path = tmp_path / "p.npy"
    expected = pts
    if kind == "f8":
        np.save(path, pts)
    elif kind == "f4_wide":
        small = (pts - pts.mean(axis=0)).astype(np.float32)
        np.save(path, np.column_stack([small, np.ones((len(pts), 2), np.float32)]))
        expected = small.astype(np.float64)
    elif kind == "structured":
        rec = np.zeros(len(pts), dtype=[("i", "u2"), ("x", ">f8"), ("y", "<f8"), ("z", "f8")])
        rec["x"], rec["y"], rec["z"] = pts.T
        np.save(path, rec)
    elif kind == "fortran":
        np.save(path, np.asfortranarray(np.column_stack([pts, pts[:, :1]])))
    else:
        monkeypatch.setattr(hio.npy, "_MMAP_BYTES", 100)
        np.save(path, pts)
    got = load_points(path)
    assert got.flags.c_contiguous and got.dtype == np.float64
    np.testing.assert_array_equal(got, expected)


def test_npy_refusals(tmp_path, pts):
    path = tmp_path / "o.npy"
    np.save(path, np.array([[1, 2, 3]], dtype=object), allow_pickle=True)
    with pytest.raises(InvalidCloudError, match=r"Python objects"):
        load_points(path)
    np.save(path, pts[:, :2])
    with pytest.raises(InvalidCloudError, match=r"shape \(200, 2\)"):
        load_points(path)
    np.save(path, pts.astype(np.complex128))
    with pytest.raises(InvalidCloudError, match=r"real numbers"):
        load_points(path)
    np.save(path, pts)
    with pytest.raises(InvalidCloudError, match=r"declares 200 points; the limit is 10"):
        load_points(path, max_points=10)
    data = path.read_bytes()
    path.write_bytes(data[:-100])
    with pytest.raises(InvalidCloudError, match=r"truncated: header declares 200 rows of 24 bytes"):
        load_points(path)


# --------------------------------------------------------------------------- hostile / broken


def test_lying_vertex_count_fails_fast_without_allocating(tmp_path):
    header = (
        b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\n"
        b"property float x\nproperty float y\nproperty float z\nend_header\n"
    )
    path = tmp_path / "liar.ply"
    path.write_bytes(header + b"\x00" * (160 - len(header)))
    assert path.stat().st_size == 160
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(InvalidCloudError) as info:
            load_points(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert time.perf_counter() - t0 < 1.0
    assert peak < 5_000_000
    assert info.value.detail == (
        "truncated: header declares 1000000000 vertices of 12 bytes, "
        f"file has only {160 - len(header)} bytes of data"
    )


def test_lying_ascii_count_fails_before_parsing(tmp_path):
    header = (
        b"ply\nformat ascii 1.0\nelement vertex 50000000\nproperty float x\n"
        b"property float y\nproperty float z\nend_header\n"
    )
    path = tmp_path / "liar.ply"
    path.write_bytes(header + b"1 2 3\n" * 10)
    with pytest.raises(InvalidCloudError, match=r"truncated: header declares 50000000 ASCII"):
        load_points(path)


def test_lying_pcd_count(tmp_path, pts):
    path = tmp_path / "liar.pcd"
    _write_pcd(path, pts[:10], data="binary", extra=False, points_line=10**9)
    with pytest.raises(
        InvalidCloudError,
        match=r"truncated: header declares 1000000000 points of 24 bytes, "
        "file has only 240 bytes of data",
    ):
        load_points(path)


def test_max_points_is_checked_from_the_header_before_the_body(tmp_path):
    header = (
        b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\n"
        b"property float x\nproperty float y\nproperty float z\nend_header\n"
    )
    path = tmp_path / "big.ply"
    path.write_bytes(header)  # no body at all: the limit must win over "truncated"
    with pytest.raises(
        InvalidCloudError, match=r"^the file declares 1000000000 points; the limit is 5000$"
    ):
        load_points(path, max_points=5000)
    pcd = tmp_path / "big.pcd"
    _write_pcd(pcd, np.zeros((3, 3)), data="binary", extra=False, points_line=10**7)
    with pytest.raises(InvalidCloudError, match=r"declares 10000000 points; the limit is 5000"):
        read_point_cloud(pcd, max_points=5000)


def test_max_points_for_headerless_text(tmp_path, pts):
    path = tmp_path / "s.xyz"
    path.write_text("".join(f"{p[0]} {p[1]} {p[2]}\n" for p in pts.tolist()))
    with pytest.raises(InvalidCloudError, match=r"has 200 points; the limit is 199"):
        load_points(path, max_points=199)
    assert load_points(path, max_points=200).shape == (200, 3)


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian"])
def test_truncated_binary_ply(tmp_path, pts, fmt):
    path = tmp_path / "t.ply"
    write_ply(path, pts[:100], big_endian=fmt.endswith("big_endian"))
    data = path.read_bytes()
    path.write_bytes(data[:-10])
    header_len = data.index(b"end_header\n") + len(b"end_header\n")
    with pytest.raises(InvalidCloudError) as info:
        load_points(path)
    assert info.value.detail == (
        "truncated: header declares 100 vertices of 24 bytes, "
        f"file has only {len(data) - header_len - 10} bytes of data"
    )


def test_truncated_ascii_ply_and_pcd(tmp_path, pts):
    path = tmp_path / "t.ply"
    write_ply(path, pts[:100], binary=False)
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:-30]))
    with pytest.raises(InvalidCloudError, match=r"declares 100 vertices, file has only 70 vertex"):
        load_points(path)
    pcd = tmp_path / "t.pcd"
    _write_pcd(pcd, pts[:100], extra=False)
    lines = pcd.read_text().splitlines(keepends=True)
    pcd.write_text("".join(lines[:-40]))
    with pytest.raises(InvalidCloudError, match=r"declares 100 points, file has only 60 point"):
        load_points(pcd)
    pcd2 = tmp_path / "t2.pcd"
    _write_pcd(pcd2, pts[:100], data="binary")
    pcd2.write_bytes(pcd2.read_bytes()[:-1])
    with pytest.raises(InvalidCloudError, match=r"truncated: header declares 100 points of 38"):
        load_points(pcd2)


def test_ascii_ply_junk_names_the_line(tmp_path, pts):
    path = tmp_path / "j.ply"
    write_ply(path, pts[:20], binary=False)
    lines = path.read_text().splitlines(keepends=True)
    n_header = next(i for i, line in enumerate(lines) if line.startswith("end_header")) + 1
    bad = n_header + 7  # 0-based index of the 8th vertex line
    lines[bad] = lines[bad].replace(" ", " abc ", 1)
    path.write_text("".join(lines))
    with pytest.raises(InvalidCloudError, match=rf"^line {bad + 1}: 'abc' is not a number"):
        load_points(path)


@pytest.mark.parametrize(
    ("name", "bad_line", "content", "pattern"),
    [
        ("s.xyz", "1.0 2.0 oops", None, "'oops' is not a number"),
        ("s.csv", "1.0,2.0", "x,y,z", "expected at least 3 values, got 2"),
        ("s.txt", "1.0 2.0", None, "expected at least 3 values, got 2"),
        ("s.pts", "1 2 three 4", "5", "'three' is not a number"),
    ],
)
def test_text_junk_names_the_line(tmp_path, name, bad_line, content, pattern):
    sep = "," if name.endswith(".csv") else " "
    rows = [sep.join(["1.5", "2.5", str(i)]) for i in range(8)]
    rows.insert(5, bad_line)
    lines = ["# comment"] + ([content] if content else []) + rows
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    lineno = lines.index(bad_line) + 1
    with pytest.raises(InvalidCloudError, match=rf"^line {lineno}: {pattern}") as info:
        load_points(path)
    assert info.value.data["line"] == lineno


def test_nan_in_file_is_loaded_raw_but_rejected_by_cleaning(tmp_path, pts):
    bad = pts.copy()
    bad[17, 1] = np.nan
    bad[40, 2] = np.inf
    path = tmp_path / "n.ply"
    write_ply(path, bad)
    raw = load_points(path)
    assert np.isnan(raw[17, 1]) and np.isinf(raw[40, 2])
    with pytest.raises(InvalidCloudError, match=r"2 of 200 points .*first is row 17"):
        read_point_cloud(path)
    txt = tmp_path / "n.xyz"
    txt.write_text("1 2 3\nnan 1 1\n4 5 inf\n")
    assert np.isnan(load_points(txt)).sum() == 1


@pytest.mark.parametrize("name", ["a.ply", "a.pcd", "a.xyz", "a.npy", "a.csv", "noext"])
def test_empty_file(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(b"")
    with pytest.raises(InvalidCloudError, match=r"^the file is empty$"):
        load_points(path)


def test_garbage_named_ply(tmp_path):
    rng = np.random.default_rng(7)
    path = tmp_path / "g.ply"
    path.write_bytes(rng.integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(InvalidCloudError, match=r"named \.ply but is not a PLY file.*'ply'"):
        load_points(path)
    anon = tmp_path / "g.bin"
    anon.write_bytes(path.read_bytes())
    with pytest.raises(UnsupportedFormatError, match=r"binary data that is not a PLY"):
        load_points(anon)


@pytest.mark.parametrize(
    ("header", "pattern"),
    [
        (
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            b"end_header\n",
            "no z property",
        ),
        (
            b"ply\nformat ascii 1.0\nelement face 3\nproperty list uchar int v\nend_header\n",
            "no 'vertex' element",
        ),
        (b"ply\nformat utf8 1.0\nelement vertex 3\nend_header\n", "line 2.*unknown PLY format"),
        (
            b"ply\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            b"end_header\n",
            "no 'format' line",
        ),
        (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty quad x\nend_header\n", "line 4"),
        (b"ply\nformat ascii 1.0\nelement vertex many\nend_header\n", "line 3"),
        (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n", "not terminated"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
            b"property float z\nproperty float x\nend_header\n1 2 3 4\n",
            "property twice",
        ),
    ],
)
def test_bad_ply_headers(tmp_path, header, pattern):
    path = tmp_path / "h.ply"
    path.write_bytes(header + b"1 2 3\n" * 3)
    with pytest.raises(InvalidCloudError, match=pattern):
        load_points(path)


def test_header_only_ply_with_zero_vertices(tmp_path):
    path = tmp_path / "z.ply"
    path.write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 0\n"
        b"property float x\nproperty float y\nproperty float z\nend_header"
    )
    assert load_points(path).shape == (0, 3)


@pytest.mark.parametrize(
    ("header", "pattern"),
    [
        ("FIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 1\nPOINTS 1\nDATA ascii\n", "no z"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n", "TYPE line"),
        ("FIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n", "SIZE 3"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS -1\nDATA ascii\n", "POINTS line"),
        ("FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA lzma\n", "DATA lzma"),
        ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\n", "no 'DATA' line"),
    ],
)
def test_bad_pcd_headers(tmp_path, header, pattern):
    path = tmp_path / "h.pcd"
    path.write_text(header + "1 2 3\n")
    with pytest.raises(InvalidCloudError, match=pattern):
        load_points(path)


def test_pcd_width_height_mismatch_warns(tmp_path, pts):
    path = tmp_path / "w.pcd"
    _write_pcd(path, pts, extra=False)
    text = path.read_text().replace(f"WIDTH {len(pts)}", "WIDTH 7")
    path.write_text(text)
    cloud = read_point_cloud(path)
    assert cloud.n_input == len(pts)
    assert any("WIDTH x HEIGHT (7 x 1) differs from POINTS (200)" in w for w in cloud.warnings)


# --------------------------------------------------------------------------- sniffing


@pytest.mark.parametrize(
    ("head", "name", "expected"),
    [
        (b"ply\r\nformat ascii 1.0\r\n", None, "ply"),
        (b"ply\nformat binary_little_endian 1.0\n", "x.xyz", "ply"),  # magic beats extension
        (b"\x93NUMPY\x01\x00", None, "npy"),
        (b"# .PCD v0.7\nVERSION 0.7\n", None, "pcd"),
        (b"VERSION .7\nFIELDS x y z\n", "scan.PCD", "pcd"),
        (b"1 2 3\n4 5 6\n", "s.PTS", "pts"),
        (b"1 2 3\n4 5 6\n", "s.csv", "csv"),
        (b"# hi\n\n1,2,3\n", None, "csv"),
        (b"12\n1 2 3\n", None, "pts"),
        (b"1 2 3\n", "points.dat", "xyz"),
    ],
)
def test_sniff_format(head, name, expected):
    assert sniff_format(head, name) == expected
    assert expected in SUPPORTED_FORMATS


@pytest.mark.parametrize(
    ("head", "what"),
    [
        (b"PK\x03\x04....", "ZIP"),
        (b"\x89HDF\r\n", "HDF5"),
        (b"ISO-10303-21;\nHEADER;\n", "STEP"),
        (b"\x1f\x8b\x08\x00", "gzip"),
    ],
)
def test_sniff_names_foreign_formats(head, what):
    with pytest.raises(UnsupportedFormatError, match=what):
        sniff_format(head, "upload")


@pytest.mark.parametrize(
    ("head", "expected"),
    [
        (b"solid part\n facet normal 0 0 1\n", "stl"),
        (b"# Blender\nv 1 2 3\nv 4 5 6\n", "obj"),
        (b"OFF\n3 1 0\n", "off"),
    ],
)
def test_sniff_knows_mesh_formats(head, expected):
    # they were refused as foreign until meshes were analysed (issue 12)
    assert sniff_format(head, "upload") == expected


def test_sniff_rejects_text_named_as_binary_format():
    with pytest.raises(InvalidCloudError, match=r"named \.npy .*starts with text: '1 2 3"):
        sniff_format(b"1 2 3\n", "a.npy")
    with pytest.raises(InvalidCloudError, match=r"^the file is empty$"):
        sniff_format(b"", "a.ply")


def test_explicit_format_overrides_and_unknown_format(tmp_path, pts):
    path = tmp_path / "scan.dat"
    path.write_text("".join(f"{p[0]!r},{p[1]!r},{p[2]!r}\n" for p in pts.tolist()))
    np.testing.assert_array_equal(load_points(path, format=".CSV"), pts)
    assert read_point_cloud(path, format="csv").format == "csv"
    with pytest.raises(UnsupportedFormatError, match=r"'dxf' is not supported"):
        load_points(path, format="dxf")
    with pytest.raises(InvalidCloudError, match=r"not a PLY file"):
        load_points(path, format="ply")


# --------------------------------------------------------------------------- read_point_cloud


def test_read_point_cloud_maps_back_to_file_rows(tmp_path, pts):
    data = np.concatenate([pts, pts[[5, 9, 5]]])  # rows 200..202 repeat earlier rows
    path = tmp_path / "d.ply"
    write_ply(path, data)
    cloud = read_point_cloud(path, min_points=10)
    assert cloud.format == "ply" and cloud.n_input == 203 and cloud.n_duplicates == 3
    np.testing.assert_array_equal(cloud.input_index, np.arange(200))
    back = cloud.points + cloud.offset
    np.testing.assert_allclose(back, data[cloud.input_index], rtol=1e-15, atol=0)
    assert "dropped 3 duplicate points" in cloud.warnings


def test_read_point_cloud_passes_cleaning_errors_through(tmp_path):
    path = tmp_path / "line.xyz"
    t = np.linspace(0, 1, 50)
    path.write_text("".join(f"{v} {2 * v} {3 * v}\n" for v in t))
    with pytest.raises(DegenerateGeometryError, match=r"collinear"):
        read_point_cloud(path)


def test_io_does_not_import_open3d_at_module_level():
    for module in sorted(Path(hio.__file__).parent.glob("*.py")):  # every module of hks.io
        tree = ast.parse(module.read_text())
        top = [n for n in tree.body if isinstance(n, ast.Import | ast.ImportFrom)]
        names = [a.name for n in top if isinstance(n, ast.Import) for a in n.names]
        names += [n.module or "" for n in top if isinstance(n, ast.ImportFrom)]
        assert names and not any(name.startswith("open3d") for name in names), module.name


def test_multi_scan_pts_junk_names_the_line(tmp_path):
    text = "2\n1 2 3 4\n4 5 6 4\n2\n7 8 9 4\n7 8 x 4\n"
    path = tmp_path / "bad.pts"
    path.write_text(text)
    with pytest.raises(InvalidCloudError, match=r"^line 6: 'x' is not a number"):
        load_points(path)


def test_utf16_and_binary_text_are_explained(tmp_path):
    path = tmp_path / "win.xyz"
    path.write_bytes("1 2 3\n4 5 6\n".encode("utf-16"))
    with pytest.raises(UnsupportedFormatError, match="UTF-16"):
        load_points(path)
    path.write_bytes(b"1 2 3\n\x00\x01\x02\x03" * 10)
    with pytest.raises(UnsupportedFormatError, match="binary data"):
        load_points(path)
    with pytest.raises(UnsupportedFormatError, match="XYZ text but contains binary data"):
        load_points(path, format="xyz")
