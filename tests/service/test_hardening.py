"""Issue 13: one request must never take the service down.

Each test here failed on the code before the fix (the bodies, URLs, field
counts, render work, signature columns, compressed PCD, upload races, text
rows, malformed input, fsync, deletes while storing, id patterns,
deduplication and control characters), through the real app: the session's
real Redis and real workers, the TestClient over ``create_app``, or a real
uvicorn server in a thread where the HTTP server itself is under test.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import socket
import struct
import time
import tracemalloc
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_fixtures import served
from service_testkit import FAST_PARAMS, Env, Finished, assert_problem, ply_bytes, upload, wait_job

from jobs import ids
from jobs.log_config import TextFormatter
from jobs.store import DirectoryStore
from service import render as render_mod
from service.app import create_app
from service.settings import Settings
from synthetic import shapes

# -- helpers ---------------------------------------------------------------------


def _status_of(raw: bytes) -> int:
    return int(raw.split(b" ", 2)[1])


def _read_response(sock: socket.socket, timeout: float = 20) -> bytes:
    sock.settimeout(timeout)
    buf = b""
    while b"\r\n\r\n" not in buf:
        chunk = sock.recv(65536)
        if not chunk:
            break
        buf += chunk
    head, _, body = buf.partition(b"\r\n\r\n")
    length = 0
    for line in head.split(b"\r\n")[1:]:
        k, _, v = line.partition(b":")
        if k.strip().lower() == b"content-length":
            length = int(v)
    while len(body) < length:
        chunk = sock.recv(65536)
        if not chunk:
            break
        body += chunk
    return head + b"\r\n\r\n" + body


def _multipart(fields: list[tuple[str, str | bytes, str | None]], boundary: str) -> bytes:
    out = bytearray()
    for name, value, filename in fields:
        out += f"--{boundary}\r\n".encode()
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        out += f"Content-Disposition: {disp}\r\n\r\n".encode()
        out += value if isinstance(value, bytes) else value.encode()
        out += b"\r\n"
    out += f"--{boundary}--\r\n".encode()
    return bytes(out)


def _pcd_header(n: int, data: str, fields: str = "x y z") -> bytes:
    k = len(fields.split())
    return (
        f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {' '.join(['4'] * k)}\n"
        f"TYPE {' '.join(['F'] * k)}\nCOUNT {' '.join(['1'] * k)}\nWIDTH {n}\nHEIGHT 1\n"
        f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    ).encode()


def compressed_pcd(points: np.ndarray) -> bytes:
    """A binary_compressed PCD as PCL writes it: the fields one after the other, LZF."""
    from hks import lzf

    soa = b"".join(np.ascontiguousarray(points[:, i], dtype="<f4").tobytes() for i in range(3))
    packed = lzf.compress(soa)
    return (
        _pcd_header(len(points), "binary_compressed")
        + struct.pack("<II", len(packed), len(soa))
        + packed
    )


def _submit_and_wait(client: TestClient, env: Env, data: bytes, filename: str) -> dict[str, Any]:
    r = client.post(
        "/v1/clouds",
        files={"file": (filename, data)},
        data={"params": json.dumps(FAST_PARAMS)},
    )
    assert r.status_code == 202, r.text
    job, _ = wait_job(client, r.json()["job_id"], env=env, timeout=120)
    return job


# -- 1. bounded bodies ---------------------------------------------------------------


def test_a_json_body_over_the_cap_is_413_from_content_length(client) -> None:
    body = b"[" + b"{}," * 3_000_000 + b"{}]"  # 9 MB, the issue's body
    r = client.patch(
        "/v1/clouds/cld_000000000000nosuchid",
        content=body,
        headers={"Content-Type": "application/json"},
    )
    problem = assert_problem(r, 413)
    assert problem["limit_bytes"] == 64 * 1024
    r = client.post("/v1/similarity", content=body, headers={"Content-Type": "application/json"})
    assert_problem(r, 413)


def test_a_json_body_without_content_length_is_cut_off_while_reading(client) -> None:
    def chunks() -> Iterator[bytes]:
        yield b'{"labels": ['
        for _ in range(200):
            yield (
                b'"aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa",' * 20
            )
        yield b'"a"]}'

    r = client.patch(
        "/v1/clouds/cld_000000000000nosuchid",
        content=chunks(),
        headers={"Content-Type": "application/json"},
    )
    assert_problem(r, 413)


def test_json_nested_deeper_than_the_bound_is_422_not_500(client, sphere: Finished) -> None:
    deep = '{"labels": ' + "[" * 10_000 + "]" * 10_000 + "}"
    r = client.patch(
        f"/v1/clouds/{sphere.cloud_id}", content=deep, headers={"Content-Type": "application/json"}
    )
    problem = assert_problem(r, 422)
    assert "nested" in problem["detail"]
    # the labels form field of an upload, too
    r = upload(client, ply_bytes(shapes.sphere(200, seed=1)), labels="[" * 10_000 + "]" * 10_000)
    assert "nested" in assert_problem(r, 422)["detail"]


def test_multipart_with_many_fields_is_refused(client) -> None:
    fields: list[tuple[str, str | bytes, str | None]] = [
        (f"f{i}", "x" * 1000, None) for i in range(200)
    ]
    fields.append(("file", ply_bytes(shapes.sphere(200, seed=2)), "part.ply"))
    r = client.post(
        "/v1/clouds",
        content=_multipart(fields, "BOUND"),
        headers={"Content-Type": "multipart/form-data; boundary=BOUND"},
    )
    problem = assert_problem(r, 422)
    assert "parts" in problem["detail"] and problem["max_parts"] == 8


# -- 3. URLs and signature columns ---------------------------------------------------


def test_repeated_signature_columns_are_refused(client, sphere: Finished) -> None:
    r = client.get(f"/v1/clouds/{sphere.cloud_id}/signature", params={"scales": "0,0"})
    problem = assert_problem(r, 422)
    assert problem["duplicate_scales"] == [0]
    # different times nearest one stored scale are one column asked twice
    meta = client.get(f"/v1/clouds/{sphere.cloud_id}").json()
    t = meta["times"][2]
    r = client.get(f"/v1/clouds/{sphere.cloud_id}/signature", params={"times": f"{t},{t * 1.001}"})
    assert_problem(r, 422)


def test_signature_columns_over_the_cap_are_422(settings: Settings, sphere: Finished) -> None:
    capped = settings.model_copy(update={"MAX_SIGNATURE_COLUMNS": 3})
    with TestClient(create_app(capped)) as c:
        r = c.get(f"/v1/clouds/{sphere.cloud_id}/signature", params={"scales": "0,1,2,3"})
        assert assert_problem(r, 422)["max_columns"] == 3
        assert c.get(f"/v1/clouds/{sphere.cloud_id}/signature?scales=0,1,2").status_code == 200


def test_a_long_url_is_414_in_the_app(client, sphere: Finished) -> None:
    scales = ",".join(["0"] * 8000)  # 16 KiB: the issue's ~8,000 columns
    r = client.get(f"/v1/clouds/{sphere.cloud_id}/signature?scales={scales}")
    problem = assert_problem(r, 414)
    assert problem["limit_bytes"] == 8 * 1024


def test_the_http_server_refuses_a_giant_request_line_while_it_arrives(
    settings: Settings, workers: object
) -> None:
    with served(settings) as port, socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(b"GET /v1/clouds?cursor=" + b"a" * 200_000)  # no end of line yet
        raw = _read_response(s)
    assert _status_of(raw) == 414, raw[:200]
    assert b"application/problem+json" in raw


# -- 2. render work --------------------------------------------------------------------


def _reference_splat(sx, sy, depth, rgb, width, height, point_size):  # the old splatter
    n = sx.shape[0]
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    ox, oy = np.meshgrid(np.arange(point_size), np.arange(point_size))
    off = point_size // 2
    px = (np.floor(sx)[:, None] + (ox.ravel() - off)[None, :]).astype(np.int64).ravel()
    py = (np.floor(sy)[:, None] + (oy.ravel() - off)[None, :]).astype(np.int64).ravel()
    owner = np.repeat(np.arange(n), point_size * point_size)
    ok = (px >= 0) & (px < width) & (py >= 0) & (py < height)
    flat, owner = py[ok] * width + px[ok], owner[ok]
    order = np.lexsort((-depth[owner], flat))
    flat, owner = flat[order], owner[order]
    first = np.ones(flat.shape[0], dtype=bool)
    first[1:] = flat[1:] != flat[:-1]
    img.reshape(-1, 3)[flat[first]] = rgb[owner[first]]
    return img


def test_the_chunked_splatter_draws_what_the_whole_one_did(monkeypatch) -> None:
    g = np.random.default_rng(5)
    n, w, h, size = 3000, 120, 90, 5
    sx, sy = g.uniform(-5, w + 5, n), g.uniform(-5, h + 5, n)
    depth = np.round(g.uniform(0, 1, n), 2)  # ties: the lower index must win, as before
    rgb = g.integers(0, 255, (n, 3)).astype(np.uint8)
    monkeypatch.setattr(render_mod, "CHUNK_SPLATS", 1000)  # many chunks
    img = np.full((h, w, 3), 255, dtype=np.uint8)
    render_mod._splat(img, sx, sy, depth, rgb, np.arange(n), size)
    assert np.array_equal(img, _reference_splat(sx, sy, depth, rgb, w, h, size))


def test_render_work_is_bounded_and_memory_stays_small(
    settings: Settings, sphere: Finished
) -> None:
    budget = 200_000
    with TestClient(create_app(settings.model_copy(update={"RENDER_MAX_SPLATS": budget}))) as c:
        tracemalloc.start()
        try:
            r = c.get(
                f"/v1/clouds/{sphere.cloud_id}/render.png",
                params={"point_size": 16, "width": 1024, "height": 1024},
            )
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
    assert r.status_code == 200, r.text
    drawn = int(r.headers["X-HKS-Points-Drawn"])
    assert drawn > 0 and drawn * 16 * 16 <= budget
    # the picture (3 MB), its z-buffer (2 x 8 MB) and PNG; not 3000 x 256 int64 x 6
    assert peak < 40 * 2**20, peak
    img = render_mod.decode_png(r.content)
    assert (img != 255).any()


# -- 4. binary_compressed PCD -----------------------------------------------------------


def test_a_lying_compressed_pcd_fails_as_invalid_input(client, env: Env) -> None:
    lie = _pcd_header(200_000, "binary_compressed") + struct.pack("<II", 8, 2_400_000)
    job = _submit_and_wait(client, env, lie, "part.pcd")
    assert job["status"] == "failed", job
    assert job["error"]["code"] == "invalid_cloud", job
    assert job["attempts"] == 1


def test_a_compressed_pcd_is_decoded_in_the_project(client, env: Env) -> None:
    pts = shapes.sphere(600, seed=21).astype(np.float32).astype(np.float64)
    job = _submit_and_wait(client, env, compressed_pcd(pts), "part.pcd")
    assert job["status"] == "succeeded", job
    got = client.get(f"/v1/clouds/{job['cloud_id']}/points").json()
    rows = np.asarray(got["input_index"])
    assert np.allclose(np.asarray(got["points"]), pts[rows], atol=1e-6)


# -- 5. admission races -------------------------------------------------------------------


def _held_upload(port: int, source: str, body: bytes) -> socket.socket:
    """An upload whose headers and first half are sent; the rest is held back."""
    s = socket.create_connection(("127.0.0.1", port), source_address=(source, 0))
    head = (
        f"POST /v1/clouds HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; "
        f"boundary=BOUND\r\nContent-Length: {len(body)}\r\n\r\n"
    ).encode()
    s.sendall(head + body[: len(body) // 2])
    return s


def test_parallel_uploads_of_one_client_cannot_all_pass_its_bound(
    settings: Settings, workers: object
) -> None:
    bounded = settings.model_copy(update={"MAX_ACTIVE_JOBS_PER_CLIENT": 2})
    data = ply_bytes(shapes.sphere(300, seed=31))
    n = 6
    with served(bounded) as port:
        socks = []
        for i in range(n):
            body = _multipart(
                [("params", json.dumps(FAST_PARAMS), None), ("file", data + b"\n" * i, "p.ply")],
                "BOUND",
            )
            socks.append((_held_upload(port, "127.0.0.21", body), body))
        time.sleep(0.5)  # every request is in the server, its body half read
        statuses = []
        for s, body in socks:
            # refused early and closed: the rest of the body is not wanted
            with contextlib.suppress(OSError):
                s.sendall(body[len(body) // 2 :])
        for s, _ in socks:
            statuses.append(_status_of(_read_response(s)))
            s.close()
    assert statuses.count(202) == 2, statuses
    assert statuses.count(429) == n - 2, statuses


def test_a_client_that_disconnects_gives_its_reservation_back(
    settings: Settings, workers: object
) -> None:
    bounded = settings.model_copy(
        update={"MAX_UPLOADS_IN_FLIGHT_PER_CLIENT": 1, "MAX_ACTIVE_JOBS_PER_CLIENT": 0}
    )
    data = ply_bytes(shapes.sphere(300, seed=32))
    body = _multipart([("file", data, "p.ply")], "BOUND")
    with served(bounded) as port:
        first = _held_upload(port, "127.0.0.22", body)
        time.sleep(0.3)
        second = _held_upload(port, "127.0.0.22", body)
        assert _status_of(_read_response(second)) == 429  # one body in flight at a time
        second.close()
        first.close()  # gone mid-body: its reservation must come back
        deadline = time.monotonic() + 10
        while True:
            third = _held_upload(port, "127.0.0.22", body)
            third.sendall(body[len(body) // 2 :])
            status = _status_of(_read_response(third))
            third.close()
            if status == 202 or time.monotonic() > deadline:
                break
            time.sleep(0.2)
    assert status == 202


# -- 9. text rows -------------------------------------------------------------------------


def test_a_text_file_with_too_many_rows_is_refused_while_streaming(settings: Settings) -> None:
    small = settings.model_copy(update={"MAX_POINTS": 1000})
    text = b"# x y z\n" + b"0 0 0\n1 0 0\n" * 150_000  # 300k rows, 1.8 MB
    with TestClient(create_app(small)) as c:
        r = c.post("/v1/clouds", files={"file": ("part.xyz", text)})
    problem = assert_problem(r, 422)
    assert problem["max_points"] == 1000


def test_the_text_reader_stops_at_the_limit(tmp_path) -> None:
    from hks.errors import InvalidCloudError
    from hks.io import load_points

    p = tmp_path / "big.xyz"
    p.write_bytes(b"0 0 0\n1 0 0\n" * 200_000)  # 400k rows
    tracemalloc.start()
    try:
        with pytest.raises(InvalidCloudError, match="has 400000 points; the limit is 1000"):
            load_points(p, max_points=1000)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # counted in 1 MiB chunks before anything is parsed (not 2.4 MB of bytes, its
    # text, and 400k parsed rows: ~24 MB)
    assert peak < 4 * 2**20, peak


# -- 10. malformed input: an input error, never a retried crash -------------------------


def test_malformed_inputs_fail_as_input_errors_without_retries(client, env: Env) -> None:
    pts = shapes.sphere(300, seed=41).astype("<f4")
    dup_fields = _pcd_header(300, "binary", fields="x y z x") + np.c_[pts, pts[:, 0]].tobytes()
    neg = io.BytesIO()
    np.save(neg, np.zeros((7, 3)))
    negative_shape = neg.getvalue().replace(b"(7, 3)", b"(-7, 3)")
    for data, filename in ((dup_fields, "part.pcd"), (negative_shape, "part.npy")):
        job = _submit_and_wait(client, env, data, filename)
        assert job["status"] == "failed", (filename, job)
        assert job["error"]["code"] == "invalid_cloud", (filename, job)
        assert job["attempts"] == 1, (filename, job)


# -- 11. fsync ----------------------------------------------------------------------------


def test_the_upload_and_its_directories_are_fsynced_before_the_202(
    client, env: Env, monkeypatch
) -> None:
    synced: list[str] = []
    real = os.fsync

    def spy(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    r = upload(client, ply_bytes(shapes.sphere(200, seed=51)), params=FAST_PARAMS)
    assert r.status_code == 202, r.text
    cloud = r.json()["cloud_id"]
    clouds = str((env.data_dir / "clouds").resolve())
    assert any(p.endswith(".part") for p in synced), synced  # the file, before its rename
    assert clouds in synced, synced  # the new directory's entry
    assert f"{clouds}/{cloud}" in synced, synced  # the rename into it


# -- 12. a delete while storing -------------------------------------------------------------


def test_results_of_a_deleted_cloud_do_not_recreate_its_directory(tmp_path) -> None:
    from jobs.errors import CloudGone

    store = DirectoryStore(tmp_path)
    part = store.new_upload_path()
    part.write_bytes(b"ply\n")
    store.adopt_upload("cld_0", part, "ply")
    store.delete("cld_0")
    with pytest.raises(CloudGone):
        store.write_results("cld_0", {"points": np.zeros((3, 3))})
    assert not (tmp_path / "clouds" / "cld_0").exists()


# -- 13. full matches ---------------------------------------------------------------------


def test_ids_are_full_matches(client) -> None:
    good = ids.new_cloud_id()
    assert ids.is_valid(good, "cld") and not ids.is_valid(good + "\n", "cld")
    r = client.get("/v1/clouds", params={"cursor": good + "\n"})
    assert_problem(r, 422)


# -- 14. deduplication keeps what the user sent -------------------------------------------


def test_a_reupload_under_another_name_is_its_own_cloud(client, env: Env) -> None:
    data = ply_bytes(shapes.sphere(250, seed=61))
    first = upload(client, data, params=FAST_PARAMS, name="cube-17", labels='["bracket"]')
    assert first.status_code == 202, first.text
    again = upload(client, data, params=FAST_PARAMS, name="cube-17", labels='["bracket"]')
    assert again.headers.get("Deduplicated") == "true"
    assert again.json()["cloud_id"] == first.json()["cloud_id"]
    other = upload(client, data, params=FAST_PARAMS, name="cube-18", labels='["flange"]')
    assert other.status_code == 202 and "Deduplicated" not in other.headers
    cid = other.json()["cloud_id"]
    assert cid != first.json()["cloud_id"]
    assert client.get(f"/v1/clouds/{cid}").json()["name"] == "cube-18"
    assert client.get(f"/v1/clouds/{cid}/labels").json()["labels"] == ["flange"]


# -- 15. control characters -----------------------------------------------------------------


def test_control_characters_in_names_and_labels_are_refused(client, sphere: Finished) -> None:
    data = ply_bytes(shapes.sphere(200, seed=71))
    r = upload(client, data, name="cube\x1b[2J\x1b[31mOWNED")
    assert "control characters" in assert_problem(r, 422)["detail"]
    r = upload(client, data, labels='["ok", "bad\\nline"]')
    assert_problem(r, 422)
    r = client.patch(f"/v1/clouds/{sphere.cloud_id}", json={"labels": ["a\u202eb"]})
    assert_problem(r, 422)
    # a file name is not typed as a name: kept, its control characters made inert
    # (sent raw: httpx would percent-encode them)
    body = _multipart(
        [("params", json.dumps(FAST_PARAMS), None), ("file", data, "pa\x01rt.ply")], "BOUND"
    )
    r = client.post(
        "/v1/clouds",
        content=body,
        headers={"Content-Type": "multipart/form-data; boundary=BOUND"},
    )
    assert r.status_code == 202, r.text
    name = client.get(f"/v1/clouds/{r.json()['cloud_id']}").json()["name"]
    assert name == "pa\ufffdrt.ply"


def test_log_lines_cannot_be_forged() -> None:
    rec = logging.LogRecord(
        "uvicorn.access",
        logging.INFO,
        __file__,
        1,
        '%s - "GET %s"',
        ("1.2.3.4", "/v1/x\nFAKE"),
        None,
    )
    line = TextFormatter("api").format(rec)
    assert "\n" not in line and "/v1/x\\nFAKE" in line


def test_the_cli_prints_names_inert() -> None:
    from hks_client.cli import _safe

    assert _safe("a\x1b[31mb\nc") == "a\\x1b[31mb\\nc"
