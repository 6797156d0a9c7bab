"""Every hostile input gets a 4xx problem+json or a ``failed`` job with a reason a
person can read; odd-but-valid inputs succeed; and the service and the workers
are still there for the next good upload."""

from __future__ import annotations

import json
import os
from typing import Any

import pytest
from make_corpus import FAST, Case, cases
from service_testkit import Env, assert_problem, ply_bytes, wait_job

from synthetic import shapes

CASES = cases()
BY_NAME = {c.name: c for c in CASES}


def _raw_multipart(parts: list[tuple[list[str], bytes]]) -> tuple[bytes, dict[str, str]]:
    """Parts (header lines, value) as bytes, unencoded (httpx would escape names)."""
    out = bytearray()
    for headers, value in parts:
        out += b"--BOUND\r\n" + "".join(h + "\r\n" for h in headers).encode() + b"\r\n"
        out += value + b"\r\n"
    out += b"--BOUND--\r\n"
    return bytes(out), {"Content-Type": "multipart/form-data; boundary=BOUND"}


def _send(client: Any, case: Case) -> Any:
    if case.special == "json_body":
        return client.post("/v1/clouds", json={"file": "0 0 0"})
    if case.special == "get":
        return client.get(case.filename)
    if case.special in ("patch_body", "similarity_body"):
        url = "/v1/clouds/cld_000000000000aaaaaaaaaa" if case.special == "patch_body" else ""
        json_type = {"Content-Type": "application/json"}
        if case.special == "patch_body":
            return client.patch(url, content=case.file, headers=json_type)
        return client.post("/v1/similarity", content=case.file, headers=json_type)
    if case.special in ("many_fields", "many_part_headers", "raw_multipart"):
        parts: list[tuple[list[str], bytes]] = []
        if case.special == "many_fields":
            parts += [([f'Content-Disposition: form-data; name="f{i}"'], b"x") for i in range(200)]
        for k, v in {**({"params": case.params} if case.params else {}), **case.form}.items():
            parts.append(([f'Content-Disposition: form-data; name="{k}"'], v.encode()))
        file_headers = [f'Content-Disposition: form-data; name="file"; filename="{case.filename}"']
        if case.special == "many_part_headers":
            file_headers += [f"X-Header-{i}: {i}" for i in range(100)]
        parts.append((file_headers, case.file or b""))
        body, headers = _raw_multipart(parts)
        return client.post("/v1/clouds", content=body, headers=headers)
    form: dict[str, str] = dict(case.form)
    if case.params is not None:
        form["params"] = case.params
    if case.special == "big_name":
        form["name"] = "n" * 1000
    headers = {"Idempotency-Key": "k" * 400} if case.special == "long_idem_key" else {}
    if case.special == "no_file":
        return client.post("/v1/clouds", files={"other": ("x.txt", b"1")}, data=form)
    files: Any = [("file", (case.filename, case.file))]
    if case.special == "two_files":
        files.append(("file", ("second.ply", case.file)))
    return client.post("/v1/clouds", files=files, data=form, headers=headers)


def test_the_corpus_is_big_enough() -> None:
    assert len(CASES) >= 40
    assert len(BY_NAME) == len(CASES)


@pytest.mark.parametrize("case", [c for c in CASES if isinstance(c.expect, int)], ids=str)
def test_refused_at_the_edge(rclient, case: Case) -> None:
    r = _send(rclient, case)
    body = assert_problem(r, int(case.expect))
    assert "Traceback" not in body["detail"]


@pytest.fixture(scope="module")
def jobs(rclient, env: Env) -> dict[str, dict[str, Any]]:
    """Submit every case the worker must judge, then wait for all of them."""
    submitted: dict[str, str] = {}
    for case in CASES:
        if isinstance(case.expect, int):
            continue
        r = _send(rclient, case)
        assert r.status_code == 202, f"{case.name}: {r.status_code} {r.text}"
        submitted[case.name] = r.json()["job_id"]
    done = {
        name: wait_job(rclient, job_id, env=env, timeout=180, poll=0.1)[0]
        for name, job_id in submitted.items()
    }
    report = os.environ.get("HKS_CORPUS_REPORT")  # what each case gives, for the docs
    if report:
        rows = {n: {"status": j["status"], "error": j["error"]} for n, j in done.items()}
        for case in CASES:
            if isinstance(case.expect, int):
                r = _send(rclient, case)
                rows[case.name] = {"status": r.status_code, "detail": r.json().get("detail")}
            elif case.expect == "succeeded":
                meta = rclient.get(f"/v1/clouds/{done[case.name]['cloud_id']}").json()
                rows[case.name]["warnings"] = meta["diagnostics"].get("warnings")
        with open(report, "w") as f:
            json.dump(rows, f, indent=1)
    return done


@pytest.mark.parametrize("case", [c for c in CASES if c.expect == "failed"], ids=str)
def test_failed_with_a_reason(jobs, case: Case) -> None:
    job = jobs[case.name]
    assert job["status"] == "failed", job
    err = job["error"]
    assert err["code"] not in ("internal_error", "worker_crashed", "worker_lost"), err
    if case.code:
        assert err["code"] == case.code, err
    assert err["detail"] and len(err["detail"]) >= 10 and "Traceback" not in err["detail"]
    assert job["attempts"] == 1, "bad input must not be retried"


@pytest.mark.parametrize("case", [c for c in CASES if c.expect == "succeeded"], ids=str)
def test_odd_but_valid_succeeds(rclient, jobs, case: Case) -> None:
    job = jobs[case.name]
    assert job["status"] == "succeeded", job
    meta = rclient.get(f"/v1/clouds/{job['cloud_id']}").json()
    if case.name == "two_far_clusters":
        assert meta["diagnostics"]["components"] == 2, meta["diagnostics"]
        assert meta["diagnostics"]["warnings"], meta["diagnostics"]
    if case.name in ("path_traversal_name", "control_chars_in_name"):
        assert "/" not in (meta["name"] or "") and ".." not in (meta["name"] or "")


def test_still_up_and_the_next_good_upload_succeeds(rclient, jobs, env: Env) -> None:
    assert rclient.get("/healthz").status_code == 200
    assert rclient.get("/readyz").status_code == 200
    assert env.extra["workers"].poll() is None, "the worker supervisor died"
    data = ply_bytes(shapes.sphere(800, seed=99))
    r = rclient.post(
        "/v1/clouds", files={"file": ("ok.ply", data)}, data={"params": json.dumps(FAST)}
    )
    assert r.status_code == 202, r.text
    job, _ = wait_job(rclient, r.json()["job_id"], env=env, timeout=120)
    assert job["status"] == "succeeded", job
