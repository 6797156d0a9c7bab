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
    #: extra: "no_file", "two_files", "json_body", "big_name", "long_idem_key"
    special: str | None = None
    note: str = ""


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
    add(Case("stl_ascii", 415, b"solid part\n facet normal 0 0 1\n", "part.stl"))
    add(Case("obj_mesh", 415, b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "part.obj"))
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
    add(Case("xyz_two_columns", "failed", b"0 0\n1 1\n2 2\n" * 50, "part.xyz"))
    add(Case("csv_header_only", "failed", b"x,y,z\n", "part.csv"))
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
