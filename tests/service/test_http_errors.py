"""Every error path answers the right status as application/problem+json (RFC 9457)."""

from __future__ import annotations

import json

import pytest
from service_testkit import MAX_UPLOAD, Finished, assert_problem, ply_bytes, upload, wait_job

from synthetic import shapes


def test_upload_over_the_limit_is_413_and_leaves_nothing(client, env) -> None:
    before = set((env.data_dir / "uploads").glob("*"))
    big = b"ply\nformat ascii 1.0\n" + b"0 0 0\n" * (MAX_UPLOAD // 6 + 10)
    body = assert_problem(upload(client, big), 413)
    assert body["limit_bytes"] == MAX_UPLOAD
    assert set((env.data_dir / "uploads").glob("*")) == before


def test_413_from_content_length_before_reading(client) -> None:
    r = client.post(
        "/v1/clouds",
        content=b"x",
        headers={
            "content-type": "multipart/form-data; boundary=b",
            "content-length": str(10 * MAX_UPLOAD),
        },
    )
    assert_problem(r, 413)


@pytest.mark.parametrize(
    ("data", "filename"),
    [
        (b"PK\x03\x04" + b"\0" * 100, "scan.zip"),
        (b"\x89PNG\r\n\x1a\n" + b"\0" * 100, "photo.png"),
        (b"ISO-10303-21;\nHEADER;\n", "part.step"),  # STL is a mesh format now (issue 12)
        (b"this is not a ply file\n", "part.ply"),
    ],
)
def test_unreadable_formats_are_415(client, data: bytes, filename: str) -> None:
    assert_problem(upload(client, data, filename=filename), 415)


def test_non_multipart_is_415(client) -> None:
    r = client.post("/v1/clouds", json={"file": "nope"})
    assert_problem(r, 415)


def test_missing_file_part_is_422(client) -> None:
    r = client.post("/v1/clouds", data={"name": "x"}, files={"other": ("a.txt", b"1 2 3\n")})
    assert_problem(r, 422)


def test_empty_file_is_422(client) -> None:
    assert_problem(upload(client, b""), 422)


@pytest.mark.parametrize(
    "params",
    [
        {"n_eigenpairs": 1},
        {"n_eigenpairs": 10_000},
        {"method": "fem"},
        {"times": [0.1, 0.05]},
        {"no_such_param": 1},
    ],
)
def test_bad_params_are_422_and_name_the_field(client, params) -> None:
    body = assert_problem(upload(client, ply_bytes(shapes.sphere(200)), params=params), 422)
    assert body["errors"][0]["loc"][0] == "params"


def test_params_that_are_not_json_are_422(client) -> None:
    r = client.post(
        "/v1/clouds",
        files={"file": ("a.ply", ply_bytes(shapes.sphere(200)))},
        data={"params": "{n_eigenpairs: 3"},
    )
    assert_problem(r, 422)


@pytest.mark.parametrize(
    "path",
    [
        "/v1/clouds/cld_00000000000000000000ff",
        "/v1/clouds/not-an-id",
        "/v1/clouds/cld_00000000000000000000ff/signature",
        "/v1/clouds/cld_00000000000000000000ff/maxima",
        "/v1/clouds/cld_00000000000000000000ff/points",
        "/v1/jobs/job_00000000000000000000ff",
        "/v1/jobs/../../etc/passwd",
        "/v1/no-such-route",
    ],
)
def test_unknown_ids_and_routes_are_404(client, path: str) -> None:
    assert_problem(client.get(path), 404)


def test_wrong_method_is_405(client) -> None:
    r = client.put("/v1/clouds")
    assert_problem(r, 405)
    assert "POST" in r.headers["allow"]


@pytest.fixture(scope="module")
def failed(client, env) -> Finished:
    """A cloud whose job failed on bad input (too few points): the core's HKSError."""
    r = upload(client, ply_bytes(shapes.sphere(12, seed=1)))
    assert r.status_code == 202
    job, seen = wait_job(client, r.json()["job_id"], env=env)
    return Finished(r.json()["cloud_id"], r.json()["job_id"], job, seen)


def test_bad_input_fails_without_retry_with_the_core_reason(failed: Finished) -> None:
    job = failed.job
    assert job["status"] == "failed"
    assert job["attempts"] == 1, "bad input must not be retried"
    assert job["error"]["code"] == "too_few_points"
    assert "point" in job["error"]["detail"]


@pytest.mark.parametrize("what", ["signature", "maxima", "points"])
def test_results_of_a_job_that_did_not_succeed_are_409(client, failed: Finished, what: str) -> None:
    body = assert_problem(client.get(f"/v1/clouds/{failed.cloud_id}/{what}"), 409)
    assert body["job_status"] == "failed" and body["job_id"] == failed.job_id


def test_metadata_of_a_failed_cloud_is_readable(client, failed: Finished) -> None:
    m = client.get(f"/v1/clouds/{failed.cloud_id}").json()
    assert m["status"] == "failed" and m["n_points"] is None and m["diagnostics"] is None


def test_cancel_of_an_ended_job_is_409(client, failed: Finished) -> None:
    body = assert_problem(client.delete(f"/v1/jobs/{failed.job_id}"), 409)
    assert body["job_status"] == "failed"


@pytest.mark.parametrize(
    ("query", "status"),
    [
        ({"scales": "abc"}, 422),
        ({"scales": "0,999"}, 422),
        ({"scales": "0", "times": "0.1"}, 422),
        ({"times": "-1"}, 422),
        ({"format": "xml"}, 422),
    ],
)
def test_bad_signature_queries(client, sphere: Finished, query, status) -> None:
    assert_problem(client.get(f"/v1/clouds/{sphere.cloud_id}/signature", params=query), status)


@pytest.mark.parametrize(
    ("query", "status"),
    [
        ({"scale": 999}, 422),
        ({"scale": -1}, 422),
        ({"scale": 1, "t": 0.5}, 422),
        ({"t": 0}, 422),
        ({"limit": 0}, 422),
        ({"kind": "nope"}, 422),
        ({"kind": "persistent", "scale": 999}, 422),
        ({"kind": "persistent", "min_persistence": -1}, 422),
        ({"kind": "persistent", "cut": "nope"}, 422),
    ],
)
def test_bad_maxima_queries(client, sphere: Finished, query, status) -> None:
    assert_problem(client.get(f"/v1/clouds/{sphere.cloud_id}/maxima", params=query), status)


def test_bad_cursor_and_limit_are_422(client) -> None:
    assert_problem(client.get("/v1/clouds", params={"cursor": "zzz"}), 422)
    assert_problem(client.get("/v1/clouds", params={"limit": 0}), 422)


def test_idempotency_key_reused_for_another_file_is_422(client) -> None:
    a = upload(client, ply_bytes(shapes.sphere(300, seed=1)), headers={"Idempotency-Key": "k-1"})
    assert a.status_code == 202
    b = upload(client, ply_bytes(shapes.sphere(300, seed=2)), headers={"Idempotency-Key": "k-1"})
    assert_problem(b, 422)
    same_file_other_params = upload(
        client,
        ply_bytes(shapes.sphere(300, seed=1)),
        params={"n_eigenpairs": 12},
        headers={"Idempotency-Key": "k-1"},
    )
    assert_problem(same_file_other_params, 422)
    wait_job(client, a.json()["job_id"])


def test_validation_problem_lists_errors(client) -> None:
    body = assert_problem(client.get("/v1/clouds", params={"limit": "many"}), 422)
    assert body["errors"] and body["errors"][0]["loc"] == ["query", "limit"]
    json.dumps(body)


def test_a_cloud_over_the_point_cap_fails_as_invalid(client, env) -> None:
    r = upload(client, ply_bytes(shapes.sphere(500)), params={"max_points": 100})
    job, _ = wait_job(client, r.json()["job_id"], env=env)
    assert job["status"] == "failed" and job["attempts"] == 1
    assert job["error"]["code"] == "invalid_cloud", job
