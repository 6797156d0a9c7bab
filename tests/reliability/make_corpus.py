"""A corpus of hostile and odd uploads, generated (nothing binary is committed).

``python tests/reliability/make_corpus.py OUT_DIR`` writes every case's file
and an ``index.json``; the tests call :func:`cases` directly.  Each case says
what the service must answer:

* an HTTP status (4xx, problem+json) when the API can tell from the request
  itself or the file's first bytes (size, media type, form, params, a header
  that declares too many points);
* ``"failed"`` when only a full parse or the analysis can tell (the worker
  fails the job with a code and a human-readable detail, without retries);
* ``"succeeded"`` for inputs that are odd but valid (a single plane, two
  far-apart clusters, a lying file name with good content).
"""

from __future__ import annotations

import gzip
import io
import json
import struct
import sys
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hks.io import write_ply
from synthetic import shapes

#: small analyses: the corpus is about input handling, not accuracy
FAST = {"n_eigenpairs": 12, "n_scales": 8}
N = 600


@dataclass
class Case:
    def __str__(self) -> str:
        return self.name

    name: str
    expect: int | str  # HTTP status, "failed" or "succeeded"
    file: bytes | None = b""
    filename: str = "part.ply"
    params: str | None = field(default_factory=lambda: json.dumps(FAST))
    #: the job's error code when ``expect == "failed"`` (None: any non-internal code)
    code: str | None = None
    #: extra: "no_file", "two_files", "json_body", "big_name", "long_idem_key",
    #: "many_fields", "many_part_headers", "raw_multipart" (``form`` sent as raw parts,
    #: names and values as given), or not an upload at all: "patch_body" /
    #: "similarity_body" (``file`` is the JSON body), "get" (``filename`` is the URL)
    special: str | None = None
    note: str = ""
    #: more text fields of the upload form (name, labels, ...)
    form: dict[str, str] = field(default_factory=dict)


def _ply(points: np.ndarray, **kw: Any) -> bytes:
    buf = io.BytesIO()
    write_ply(buf, np.asarray(points, dtype=np.float64), **kw)
    return buf.getvalue()


def _ascii_ply(rows: list[str], n: int | None = None, extra_header: str = "") -> bytes:
    count = len(rows) if n is None else n
    head = (
        "ply\nformat ascii 1.0\n"
        f"element vertex {count}\nproperty float x\nproperty float y\nproperty float z\n"
        f"{extra_header}end_header\n"
    )
    return (head + "\n".join(rows) + "\n").encode()


def _reads(head: bytes, filename: str) -> bool:
    from hks.io import sniff_format

    try:
        sniff_format(head, filename)
    except Exception:
        return False
    return True


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)


def _sphere(seed: int, n: int = N) -> np.ndarray:
    return shapes.sphere(n, seed=seed)


def cases() -> list[Case]:
    r = _rng(0)
    good = _ply(_sphere(1))
    sphere_pts = _sphere(2)
    xyz_text = "\n".join(" ".join(f"{v:.9f}" for v in p) for p in _sphere(3)).encode()
    c: list[Case] = []
    add = c.append

    # -- refused at the edge: the bytes or the request say enough -------------
    add(Case("empty_file", 422, b"", note="no bytes at all"))
    add(Case("garbage_named_ply", 415, r.bytes(4096), note="random binary named .ply"))
    add(Case("text_named_ply", 415, xyz_text, note="XYZ text named .ply"))
    bomb = gzip.compress(b"0 0 0\n" * (4 * 2**20), compresslevel=9)  # 24 MiB -> ~25 KiB
    add(Case("gzip_bomb", 415, bomb, "bomb.ply.gz", note="24 MiB of text in ~25 KiB of gzip"))
    add(Case("gzip_named_ply", 415, gzip.compress(good), "part.ply"))
    zbuf = io.BytesIO()
    with zipfile.ZipFile(zbuf, "w") as z:
        z.writestr("part.ply", good)
    add(Case("zip_archive", 415, zbuf.getvalue(), "part.zip"))
    add(Case("png_named_ply", 415, b"\x89PNG\r\n\x1a\n" + r.bytes(200), "part.ply"))
    add(Case("pdf", 415, b"%PDF-1.7\n" + r.bytes(200), "scan.pdf"))
    # meshes are accepted (issue 12); a broken one fails its job with the reason
    add(
        Case(
            "stl_ascii_broken",
            "failed",
            b"solid part\n facet normal 0 0 1\n",
            "part.stl",
            code="invalid_cloud",
            note="one facet without vertices",
        )
    )
    add(
        Case(
            "obj_points_only",
            "failed",
            b"v 0 0 0\nv 1 0 0\nv 0 1 0\n",
            "part.obj",
            code="invalid_cloud",
            note="an OBJ without faces",
        )
    )
    add(Case("step_cad", 415, b"ISO-10303-21;\nHEADER;\n", "part.step"))
    add(Case("utf16_text", 415, "0 0 0\n1 1 1\n".encode("utf-16"), "part.xyz"))
    las = b"LASF" + r.bytes(400)
    # LAS is read by the core when laspy is there: then the worker judges the garbage.
    # laspy loops over the header's (garbage, up to 2^32) VLR count: only the job's time
    # limit stops it (the tests' app sets JOB_TIMEOUT_S=30)
    if _reads(las, "scan.las"):
        add(Case("las_garbage", "failed", las, "scan.las", code="timeout", note="time limit"))
    else:
        add(Case("las_garbage", 415, las, "scan.las"))
    add(Case("bzip2", 415, b"BZh91AY&SY" + r.bytes(100), "part.xyz.bz2"))
    add(Case("npy_named_but_text", 415, xyz_text, "part.npy"))
    add(
        Case(
            "lying_count_1e9",
            422,
            _ascii_ply(["0 0 0"] * 3, n=10**9),
            note="100-byte PLY that claims 10^9 vertices: refused from the header",
        )
    )
    pcd_lie = (
        b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        b"WIDTH 1000000000\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1000000000\n"
        b"DATA ascii\n0 0 0\n"
    )
    add(Case("pcd_lying_count_1e9", 422, pcd_lie, "part.pcd"))
    add(Case("too_large", 413, b"ply\n" + b"\0" * (3 * 2**20), note="over MAX_UPLOAD_BYTES"))
    add(Case("multipart_without_file", 422, None, special="no_file"))
    add(Case("two_file_parts", 422, good, special="two_files"))
    add(Case("not_multipart", 415, None, special="json_body"))
    add(Case("params_invalid_json", 422, good, params="{not json"))
    add(Case("params_not_object", 422, good, params="[1, 2, 3]"))
    add(Case("params_unknown_key", 422, good, params='{"n_eigenpair": 10}'))
    add(Case("params_eigenpairs_out_of_range", 422, good, params='{"n_eigenpairs": 100000}'))
    add(Case("params_negative_t", 422, good, params='{"t": -1.0}'))
    add(Case("params_nan_t_factor", 422, good, params='{"t_factor": NaN}'))
    add(Case("params_times_decreasing", 422, good, params='{"times": [2.0, 1.0]}'))
    add(Case("params_wrong_type", 422, good, params='{"n_scales": "many"}'))
    add(Case("params_huge_field", 422, good, params=json.dumps({"x": "a" * 70_000})))
    add(Case("name_too_long", 422, good, special="big_name"))
    add(Case("idempotency_key_too_long", 422, good, special="long_idem_key"))

    # -- found by the worker's full parse or by the analysis ------------------
    tb = _ply(sphere_pts)
    add(Case("truncated_binary_ply", "failed", tb[: len(tb) // 2], code="invalid_cloud"))
    add(
        Case(
            "lying_count_small",
            "failed",
            _ply(sphere_pts).replace(b"element vertex 600", b"element vertex 90000"),
            code="invalid_cloud",
            note="declares 90 000 vertices, holds 600: checked against the file size",
        )
    )
    rows = [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in _sphere(4)]
    rows[100] = "1.0 banana 2.0"
    add(Case("ascii_ply_text_in_numbers", "failed", _ascii_ply(rows), code="invalid_cloud"))
    nan = _sphere(5).copy()
    nan[10, 1] = np.nan
    add(Case("nan_coordinates", "failed", _ply(nan), code="invalid_cloud"))
    inf = _sphere(6).copy()
    inf[20, 2] = np.inf
    add(Case("inf_coordinates", "failed", _ply(inf), code="invalid_cloud"))
    add(Case("all_identical", "failed", _ply(np.ones((N, 3)))))
    add(Case("three_points", "failed", _ply(np.eye(3))))
    t = np.linspace(0, 1, N)
    add(Case("collinear", "failed", _ply(np.c_[t, 2 * t, 3 * t])))
    huge = _sphere(7) * 1e30
    add(Case("coordinates_1e30", "succeeded", _ply(huge), note="a sphere of radius 1e30"))
    add(
        Case(
            "offset_1e30",
            "failed",
            _ply(_sphere(15) + 1e30),
            note="a unit sphere 1e30 away: float64 cannot tell its points apart",
        )
    )
    add(Case("zero_vertices", "failed", _ascii_ply([], n=0)))
    add(
        Case(
            "ply_no_end_header",
            "failed",
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n0 0 0\n",
            code="invalid_cloud",
        )
    )
    add(
        Case(
            "ply_unknown_format",
            "failed",
            b"ply\nformat binary_middle_endian 1.0\nelement vertex 1\nproperty float x\n"
            b"property float y\nproperty float z\nend_header\n" + b"\0" * 12,
            code="invalid_cloud",
        )
    )
    add(
        Case(
            "ply_list_property",
            "failed",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty list uchar int x\n"
            b"property float y\nproperty float z\nend_header\n1 0 0 0\n",
            code="invalid_cloud",
        )
    )
    add(
        Case(
            "ply_missing_z",
            "failed",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
            b"end_header\n0 0\n",
            code="invalid_cloud",
        )
    )
    add(Case("xyz_two_columns", 415, b"0 0\n1 1\n2 2\n" * 50, "part.xyz"))
    add(Case("csv_header_only", 415, b"x,y,z\n", "part.csv"))
    npy_obj = io.BytesIO()
    np.save(npy_obj, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    add(Case("npy_pickled_objects", "failed", npy_obj.getvalue(), "part.npy"))
    npy_2d = io.BytesIO()
    np.save(npy_2d, r.random((N, 2)))
    add(Case("npy_wrong_shape", "failed", npy_2d.getvalue(), "part.npy"))
    pcd_bin = (
        b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        b"WIDTH 500\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 500\nDATA binary\n"
        + struct.pack("<30f", *([0.5] * 30))
    )
    add(Case("pcd_binary_truncated", "failed", pcd_bin, "part.pcd", code="invalid_cloud"))

    # -- odd but valid: must succeed ------------------------------------------
    g = _rng(11)
    plane = np.c_[g.random((N, 2)), np.zeros(N)]
    add(Case("single_plane", "succeeded", _ply(plane), note="an open surface with a boundary"))
    two = np.r_[_sphere(8, N // 2), _sphere(9, N // 2) + np.array([1000.0, 0, 0])]
    add(Case("two_far_clusters", "succeeded", _ply(two), note="two components: a warning"))
    add(Case("ply_named_xyz", "succeeded", _ply(_sphere(10)), "part.xyz", note="bytes win"))
    add(
        Case(
            "path_traversal_name",
            "succeeded",
            _ply(_sphere(12)),
            "../../../../etc/passwd.ply",
            note="only the base name is kept; the file goes under the cloud's directory",
        )
    )
    add(
        Case(
            "control_chars_in_name",
            "succeeded",
            _ply(_sphere(13)),
            "pa\x01rt\x1b[31m.ply",
            note="control characters in the name are kept as text, never interpreted",
        )
    )
    add(Case("big_endian_ply", "succeeded", _ply(_sphere(14), big_endian=True)))
    c.extend(hardening_cases(good))
    return c


def _pcd_head(n: int, data: str, fields: str = "x y z", sizes: str | None = None) -> bytes:
    k = len(fields.split())
    return (
        f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {sizes or ' '.join(['4'] * k)}\n"
        f"TYPE {' '.join(['F'] * k)}\nCOUNT {' '.join(['1'] * k)}\nWIDTH {n}\nHEIGHT 1\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    ).encode()


def _npy(shape_text: str, body: bytes, descr: str = "<f8") -> bytes:
    """An NPY v1.0 file whose header says ``shape_text`` whatever the body holds."""
    head = f"{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_text}, }}"
    pad = 64 - (10 + len(head) + 1) % 64
    head = head + " " * pad + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(head)) + head.encode() + body


def hardening_cases(good: bytes) -> list[Case]:
    """Issue 13: size lies, shape lies, huge field counts, deep JSON, giant URLs."""
    pts = _sphere(30).astype("<f4")
    soa = b"".join(np.ascontiguousarray(pts[:, i]).tobytes() for i in range(3))
    literal = bytearray()  # LZF of only literal runs (hks.lzf.compress, written out here)
    for i in range(0, len(soa), 32):
        literal.append(len(soa[i : i + 32]) - 1)
        literal += soa[i : i + 32]
    deep = "[" * 10_000 + "]" * 10_000
    c = [
        Case(
            "pcd_compressed_8_byte_body",
            "failed",
            _pcd_head(200_000, "binary_compressed") + struct.pack("<II", 8, 2_400_000),
            "part.pcd",
            code="invalid_cloud",
            note="Open3D returned 200,000 points of the worker's heap",
        ),
        Case(
            "pcd_compressed_size_lie",
            "failed",
            _pcd_head(N, "binary_compressed") + struct.pack("<II", 10**9, len(soa)) + literal,
            "part.pcd",
            code="invalid_cloud",
            note="compressed size larger than the file",
        ),
        Case(
            "pcd_compressed_uncompressed_lie",
            "failed",
            _pcd_head(N, "binary_compressed") + struct.pack("<II", len(literal), 12) + literal,
            "part.pcd",
            code="invalid_cloud",
            note="uncompressed size that is not POINTS x the point size",
        ),
        Case(
            "pcd_compressed_backref_before_start",
            "failed",
            _pcd_head(N, "binary_compressed")
            + struct.pack("<II", 2, len(soa))
            + bytes([0xE0, 0xFF]),
            "part.pcd",
            code="invalid_cloud",
            note="an LZF back reference before the output's start",
        ),
        Case(
            "pcd_compressed_short_output",
            "failed",
            _pcd_head(N, "binary_compressed")
            + struct.pack("<II", len(literal) // 2, len(soa))
            + bytes(literal[: (len(literal) // 2) // 33 * 33]),
            "part.pcd",
            code="invalid_cloud",
            note="decodes to fewer bytes than declared",
        ),
        Case(
            "pcd_duplicate_fields",
            "failed",
            _pcd_head(N, "binary", fields="x y z x") + np.c_[pts, pts[:, 0]].tobytes(),
            "part.pcd",
            code="invalid_cloud",
            note="was a numpy ValueError, retried as a crash",
        ),
        Case(
            "pcd_size_count_mismatch",
            "failed",
            _pcd_head(N, "binary", sizes="4 4") + pts.tobytes(),
            "part.pcd",
            code="invalid_cloud",
        ),
        Case(
            "npy_negative_shape",
            "failed",
            _npy("(-7, 3)", b"\0" * 168),
            "part.npy",
            code="invalid_cloud",
        ),
        Case(
            "npy_shape_lie_1e7",
            "failed",
            _npy("(10000000, 3)", b"\0" * 240),
            "part.npy",
            code="invalid_cloud",
            note="10^7 rows declared, 10 in the file",
        ),
        Case(
            "npy_3d_shape",
            "failed",
            _npy("(100, 3, 2)", b"\0" * 4800),
            "part.npy",
            code="invalid_cloud",
        ),
        Case(
            "text_over_max_points",
            422,
            b"0 0 0\n" * 202_000,
            "part.xyz",
            note="202,000 lines against MAX_POINTS 200,000: counted while streaming",
        ),
        Case(
            "text_one_giant_number",
            415,
            b"7" * 200_000,
            "part.xyz",
            note="one line, one number: no row of 3 numbers, refused at upload (text sniffing)",
        ),
        Case(
            "ply_count_of_5000_digits",
            422,
            _ascii_ply(["0 0 0"] * 3).replace(
                b"element vertex 3", b"element vertex " + b"9" * 5000
            ),
            note="int() refuses over 4300 digits: was a ValueError",
        ),
        Case(
            "pcd_points_of_5000_digits",
            422,
            _pcd_head(3, "ascii").replace(b"POINTS 3", b"POINTS " + b"9" * 5000) + b"0 0 0\n",
            "part.pcd",
        ),
        Case(
            "ply_unicode_digit_count",
            "failed",
            _ascii_ply(["0 0 0"] * 3).replace(b"element vertex 3", "element vertex ³".encode()),
            code="invalid_cloud",
            note="'³'.isdigit() is true, int('³') fails",
        ),
        Case(
            "pcd_huge_field_count",
            "failed",
            _pcd_head(N, "binary")
            .replace(b"COUNT 1 1 1", b"COUNT 1 1 1")
            .replace(b"FIELDS x y z", b"FIELDS x y z rgb")
            .replace(b"SIZE 4 4 4", b"SIZE 4 4 4 4")
            .replace(b"TYPE F F F", b"TYPE F F F F")
            .replace(b"COUNT 1 1 1", b"COUNT 1 1 1 999999999999")
            + pts.tobytes(),
            "part.pcd",
            code="invalid_cloud",
        ),
        Case("many_form_fields", 422, good, special="many_fields", note="200 text fields"),
        Case("many_part_headers", 422, good, special="many_part_headers", note="100 headers"),
        Case(
            "unknown_field_over_64k",
            422,
            good,
            special="raw_multipart",
            form={"extra": "x" * 70_000},
        ),
        Case("labels_nested_10000_deep", 422, good, form={"labels": deep}, note="was a 500"),
        Case("params_nested_10000_deep", 422, good, params='{"a": ' + deep + "}"),
        Case("labels_not_a_list", 422, good, form={"labels": '{"a": 1}'}),
        Case("labels_control_chars", 422, good, form={"labels": '["ok", "a\\u001b[2Jb"]'}),
        Case(
            "name_control_chars",
            422,
            good,
            form={"name": "cube\x1b[31m\nFAKE LOG LINE"},
            special="raw_multipart",
        ),
        Case(
            "patch_body_9mb",
            413,
            b"[" + b"{}," * 3_000_000 + b"{}]",
            special="patch_body",
            note="grew the API by 221 MB",
        ),
        Case(
            "patch_labels_nested_10000_deep",
            422,
            ('{"labels": ' + deep + "}").encode(),
            special="patch_body",
            note="was a 500",
        ),
        Case(
            "similarity_body_9mb",
            413,
            b'{"a": "' + b"a" * 9_000_000 + b'"}',
            special="similarity_body",
        ),
        Case(
            "giant_query_string",
            414,
            None,
            "/v1/clouds?cursor=" + "a" * 20_000,
            special="get",
        ),
        Case(
            "signature_8000_columns",
            414,
            None,
            "/v1/clouds/cld_000000000000aaaaaaaaaa/signature?scales=" + ",".join(["0"] * 8000),
            special="get",
        ),
        Case(
            "percent_encoded_newline_in_path",
            404,
            None,
            "/v1/clouds/cld_x%0A2026-12-13%20ERROR%20forged",
            special="get",
        ),
    ]
    return c


def write(out: Path) -> list[dict[str, Any]]:
    out.mkdir(parents=True, exist_ok=True)
    index = []
    for case in cases():
        if case.file is not None:
            (out / f"{case.name}.bin").write_bytes(case.file)
        index.append(
            {
                "name": case.name,
                "expect": case.expect,
                "filename": case.filename,
                "params": case.params,
                "special": case.special,
                "note": case.note,
            }
        )
    (out / "index.json").write_text(json.dumps(index, indent=1))
    return index


if __name__ == "__main__":
    target = Path(sys.argv[1] if len(sys.argv) > 1 else "corpus")
    print(f"{len(write(target))} cases in {target}")
