"""A new user's first hour (issue 15), as the user calls things: curl against the real
app behind uvicorn, the ``hks`` command, the Python client; real Redis and workers."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from service_testkit import FAST_PARAMS, ply_bytes

import hks_client
from api_schemas.jobs import FINAL_STAGE, STAGES
from hks.io import write_ply
from hks_client import HKSClient, InvalidInput
from hks_client import errors as E
from hks_client.cli import cli
from synthetic import shapes

#: analyses with a global descriptor (it needs n_eigenpairs >= 31)
DESCRIBED = {"n_eigenpairs": 40, "n_scales": 24}
REPO = Path(__file__).resolve().parents[2]


def curl(*args: str, cwd: Path) -> tuple[int, dict]:  # type: ignore[type-arg]
    """``curl -s`` as a user types it: (HTTP status, JSON body)."""
    r = subprocess.run(
        ["curl", "-s", "-w", "\n%{http_code}", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    body, _, status = r.stdout.rpartition("\n")
    return int(status), json.loads(body)


def run(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(cli, list(args), catch_exceptions=False)
    return r.exit_code, r.stdout, r.stderr


@pytest.fixture(scope="module")
def hc(client) -> HKSClient:  # type: ignore[no-untyped-def]
    return HKSClient(http=client)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("first-hour")
    write_ply(d / "cube.ply", shapes.cube(2000, seed=15))
    (d / "two.txt").write_text("".join(f"{i}.5 {i}.25\n" for i in range(200)))
    (d / "prose.txt").write_text("Dear colleague,\nplease find attached the scan of part 17.\n")
    return d


# --------------------------------------------------------------- 1, 2: uploads


def test_a_file_name_instead_of_the_file_is_415_and_says_so(live_url: str, files: Path) -> None:
    status, body = curl("-F", "file=cube.ply", f"{live_url}/v1/clouds", cwd=files)
    assert status == 415 and body["type"].endswith(":unsupported-media-type")
    assert body["detail"] == (
        "the file part holds 8 bytes of text, not a point cloud: did you mean -F file=@cube.ply?"
    )


@pytest.mark.parametrize(
    ("name", "says"),
    [
        ("two.txt", "its rows hold 2 numbers, not 3 (x y z)"),
        ("prose.txt", "no line holds 3 numbers (x y z)"),
    ],
)
def test_text_that_is_not_a_cloud_is_415_at_upload(
    live_url: str, files: Path, name: str, says: str
) -> None:
    size = (files / name).stat().st_size
    status, body = curl("-F", f"file=@{name}", f"{live_url}/v1/clouds", cwd=files)
    assert status == 415, body
    assert body["detail"].startswith(f"the file part holds {size} bytes of text, not a point cloud")
    assert says in body["detail"]


def test_a_real_text_cloud_is_still_accepted(live_url: str, files: Path) -> None:
    pts = shapes.sphere(300, seed=2)
    (files / "ok.xyz").write_text("x y z\n" + "".join(f"{a} {b} {c} 7\n" for a, b, c in pts))
    status, body = curl(
        "-F", "file=@ok.xyz", "-F", f"params={json.dumps(FAST_PARAMS)}",
        f"{live_url}/v1/clouds", cwd=files,
    )  # fmt: skip
    assert status == 202, body


def test_wrong_form_field_names_the_file_part_and_the_parts_received(
    live_url: str, files: Path
) -> None:
    status, body = curl(
        "-F", "upload=@cube.ply", "-F", "name=cube-17", f"{live_url}/v1/clouds", cwd=files
    )
    assert status == 422, body
    assert "part named 'file'" in body["detail"]
    assert "'upload' (a file, 'cube.ply')" in body["detail"] and "'name'" in body["detail"]
    assert body["parts_received"] == ["upload", "name"]
    assert "over 65536" not in body["detail"]
    assert body["errors"], "every 422 carries errors"


# --------------------------------------------------------------- 5: the client's errors


def test_the_errors_the_readme_names_import_from_hks_client() -> None:
    readme = (REPO / "README.md").read_text()
    section = readme.split("The Python client", 1)[1].split("```python", 1)[0]
    named = set(re.findall(r"`([A-Z][A-Za-z]+)`", section))
    assert {"NotFound", "NotReady", "InvalidInput", "JobFailed", "WaitTimeout"} <= named
    for cls in named:
        assert issubclass(getattr(hks_client, cls), E.HKSClientError), cls
        assert cls in hks_client.__all__


def test_a_bad_params_key_is_invalid_input_before_uploading(hc: HKSClient) -> None:
    before = len(list(hc.iter_clouds()))
    with pytest.raises(InvalidInput) as bad:
        hc.upload(ply_bytes(shapes.sphere(500)), filename="s.ply", params={"n_eigenpair": 40})
    assert not isinstance(bad.value, ValueError)  # not pydantic's ValidationError
    assert bad.value.status == 422 and bad.value.exit_code == E.EXIT_BAD_INPUT
    assert bad.value.errors[0]["loc"] == ["params", "n_eigenpair"]
    assert "n_eigenpair" in (bad.value.detail or "")
    assert len(list(hc.iter_clouds())) == before, "nothing was uploaded"


# --------------------------------------------------------------- 6: labels, classify


@pytest.fixture(scope="module")
def library(hc: HKSClient) -> dict[str, str]:
    """Two labelled tori, two labelled cylinders, and an unlabelled torus to classify."""
    made = {}
    for key, pts, labels in (
        ("torus1", shapes.torus(2500, seed=31), ["fh-torus"]),
        ("torus2", shapes.torus(2500, seed=32), ["fh-torus"]),
        ("cyl1", shapes.cylinder(2500, seed=33), ["fh-cylinder"]),
        ("cyl2", shapes.cylinder(2500, seed=34), ["fh-cylinder"]),
        ("query", shapes.torus(2500, seed=35), None),
    ):
        created = hc.upload(ply_bytes(pts), filename=f"{key}.ply", params=DESCRIBED, name=key)
        if labels:
            hc.set_labels(created.cloud_id, labels)
        made[key] = created.job_id
    out = {}
    for key, job_id in made.items():
        job = hc.wait(job_id, timeout=180, poll=0.1)
        out[key] = job.cloud_id
    return out


def test_cloud_metadata_shows_its_labels(hc: HKSClient, library: dict[str, str]) -> None:
    assert hc.cloud(library["torus1"]).labels == ["fh-torus"]
    assert hc.cloud(library["query"]).labels == []
    assert hc.set_labels(library["query"], [" part-17 ", "part-17"]) == ["part-17"]
    assert hc.cloud(library["query"]).labels == ["part-17"] == hc.labels(library["query"])
    assert hc.set_labels(library["query"], []) == []
    assert hc.cloud(library["query"]).labels == []


def test_classify_an_unlabelled_cloud_from_a_labelled_library(
    hc: HKSClient, library: dict[str, str]
) -> None:
    got = hc.classify(library["query"], k=1)
    assert got.label == "fh-torus", got
    assert got.neighbors and got.neighbors[0].cloud_id in (library["torus1"], library["torus2"])


# --------------------------------------------------------------- 7: small mismatches


def test_a_finished_job_reports_its_final_stage_and_progress_never_passes_none(
    hc: HKSClient, live_url: str
) -> None:
    created = hc.upload(
        ply_bytes(shapes.sphere(1500, seed=7)), filename="s.ply", params=FAST_PARAMS
    )
    seen = []
    job = hc.wait(created.job_id, timeout=120, poll=0.05, on_progress=seen.append)
    assert job.stage == FINAL_STAGE == "done" and job.progress == 1.0
    assert seen and all(j.stage is not None for j in seen), [j.stage for j in seen]
    assert all(j.stage in STAGES for j in seen)
    code, out, _ = run("status", created.job_id, "--server", live_url)
    assert code == 0 and out.strip() == f"{created.job_id} succeeded 100%"


def test_a_failed_job_status_line_and_no_job_ok_in_the_worker_log(
    hc: HKSClient,
    live_url: str,
    env,  # type: ignore[no-untyped-def]
) -> None:
    created = hc.upload(
        ply_bytes(shapes.sphere(12, seed=1)), filename="tiny.ply", params=FAST_PARAMS
    )
    with pytest.raises(E.JobFailed):
        hc.wait(created.job_id, timeout=120, poll=0.05)
    code, out, _ = run("status", created.job_id, "--server", live_url)
    assert code == E.EXIT_JOB_FAILED
    assert re.fullmatch(rf"{created.job_id} failed in \w+: too_few_points: .+", out.strip()), out
    lines = [ln for ln in env.log_path.read_text().splitlines() if created.job_id in ln]
    assert any("failed: too_few_points" in ln for ln in lines), lines
    assert not any("Job OK" in ln for ln in lines), lines
    assert any("job ended failed" in ln for ln in lines), lines


def test_a_scale_out_of_range_is_422_with_errors(hc: HKSClient, library: dict[str, str]) -> None:
    with pytest.raises(InvalidInput) as bad:
        hc.maxima(library["torus1"], scale=100)
    assert bad.value.errors == [
        {"loc": ["query", "scale"], "msg": "scale 100 out of range 0..23.", "type": "value_error"}
    ]


@pytest.mark.parametrize(
    "args",
    [("maxima", "--bogus", "x"), ("status",), ("render", "cld_x", "--width", "nine"), ("nope",)],
)
def test_usage_errors_are_one_line(args: tuple[str, ...]) -> None:
    code, out, err = run(*args)
    assert code == E.EXIT_USAGE and out == ""
    assert len(err.strip().splitlines()) == 1 and err.startswith("hks: error: "), err


def test_submit_of_a_missing_file_exits_7(tmp_path: Path, live_url: str) -> None:
    code, _, err = run("submit", str(tmp_path / "missing.ply"), "--server", live_url)
    assert code == E.EXIT_BAD_INPUT == 7
    assert err.strip() == f"hks: error: {tmp_path / 'missing.ply'}: no such file"
    code, _, err = run("analyze", str(tmp_path / "missing.ply"))
    assert code == 7 and err.startswith("hks: error: ")


def test_the_readme_counts_the_diagram_scales_right() -> None:
    from hks.shape_analysis import PERSISTENCE_BUDGET, persistence_columns

    times = np.geomspace(1e-3, 1.0, 100)
    n = len(persistence_columns(PERSISTENCE_BUDGET // 100 + 1, times))
    readme = " ".join((REPO / "README.md").read_text().split())
    assert n == 17
    said = f"clouds above {PERSISTENCE_BUDGET // 100:,} points get diagrams at {n} of the stored"
    assert said in readme


# --------------------------------------------------------------- 8: what schemathesis found


def test_an_empty_cursor_is_the_first_page(hc: HKSClient, live_url: str, files: Path) -> None:
    status, body = curl(f"{live_url}/v1/clouds?cursor=&limit=2", cwd=files)
    assert status == 200 and body == hc.clouds(limit=2).model_dump(mode="json")


@pytest.mark.parametrize(
    ("path", "allow"),
    [
        ("/v1/clouds", "GET, POST"),
        ("/v1/clouds/cld_x", "DELETE, GET, PATCH"),
        ("/v1/jobs/job_x", "DELETE, GET"),
        ("/v1/clouds/cld_x/maxima", "GET"),
    ],
)
def test_a_405_names_every_method_of_the_resource(
    live_url: str, files: Path, path: str, allow: str
) -> None:
    r = subprocess.run(
        ["curl", "-si", "-X", "PUT", f"{live_url}{path}"],
        capture_output=True, text=True, timeout=30, check=True,
    )  # fmt: skip
    head = r.stdout.split("\r\n\r\n", 1)[0].lower()
    assert " 405 " in head.splitlines()[0]
    assert f"allow: {allow.lower()}" in head.splitlines(), head
    assert "content-type: application/problem+json" in head


def test_a_body_that_is_not_json_text_is_a_422_problem(
    live_url: str, files: Path, library: dict[str, str]
) -> None:
    (files / "body.bin").write_bytes(b"\x80")
    status, body = curl(
        "-X", "PATCH", "-H", "content-type: application/json", "--data-binary", "@body.bin",
        f"{live_url}/v1/clouds/{library['query']}", cwd=files,
    )  # fmt: skip
    assert status == 422 and body["type"].endswith(":invalid-input")
    assert body["errors"][0]["loc"] == ["body"] and body["errors"][0]["type"] == "json_invalid"


def test_a_malformed_multipart_body_is_a_422_not_a_500(client) -> None:  # type: ignore[no-untyped-def]
    body = b'--b\r\nContent-Disposition: form-data; name="file"\r\nX\r: y\r\n\r\n1 2 3\r\n--b--\r\n'
    r = client.post(
        "/v1/clouds", content=body, headers={"content-type": "multipart/form-data; boundary=b"}
    )
    assert r.status_code == 422, r.text
    assert r.json()["detail"].startswith("The multipart body is malformed")
