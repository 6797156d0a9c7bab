"""The ``hks`` command: local analysis, and every server command against the
real app served by uvicorn (real redis-server, real workers)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from service_testkit import ply_bytes

from api_schemas.jobs import STAGES
from hks.io import write_ply
from hks_client import errors as E
from hks_client.cli import cli
from synthetic import shapes

FAST = ["--eigenpairs", "30", "--scales", "24"]


def run(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(cli, list(args), catch_exceptions=False)
    return r.exit_code, r.stdout, r.stderr


@pytest.fixture(scope="module")
def part(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "part.ply"
    write_ply(path, shapes.cube(3000, seed=4) + np.array([500.0, 20.0, -3.0]))
    return path


@pytest.fixture(scope="module")
def submitted(live_url: str, part: Path) -> dict:  # type: ignore[type-arg]
    code, out, err = run(
        "submit",
        str(part),
        "--server",
        live_url,
        *FAST,
        "--name",
        "part",
        "--wait",
        "--timeout",
        "120",
        "--json",
    )
    assert code == 0, err
    return json.loads(out)


def test_submit_wait_reports_success(submitted: dict) -> None:  # type: ignore[type-arg]
    assert submitted["cloud_id"].startswith("cld_")
    assert submitted["job"]["status"] == "succeeded" and submitted["job"]["progress"] == 1.0


def test_submit_prints_the_id_and_draws_progress(live_url: str, part: Path) -> None:
    code, out, err = run("submit", str(part), "--server", live_url, *FAST, "--wait")
    assert code == 0, err
    assert out.strip().startswith("cld_") and len(out.strip().splitlines()) == 1
    # not a terminal: one line per stage instead of a bar, ending with succeeded
    lines = err.strip().splitlines()
    assert lines[-1] == "succeeded 100%", err
    assert all(line.split()[0] in (*STAGES, "queued", "running", "succeeded") for line in lines)


def test_maxima_table_and_json(live_url: str, submitted: dict) -> None:  # type: ignore[type-arg]
    cid = submitted["cloud_id"]
    code, out, err = run("maxima", cid, "--server", live_url, "--limit", "5", "--scale", "2")
    assert code == 0, err
    lines = out.strip().splitlines()
    assert lines[0].startswith("# t=") and "scale=2" in lines[0]
    assert lines[1].split("\t")[:2] == ["point_index", "input_index"]
    assert 1 <= len(lines) - 2 <= 5
    code, out, _ = run("maxima", cid, "--server", live_url, "--limit", "3", "--json")
    body = json.loads(out)
    assert code == 0 and len(body["maxima"]) <= 3 and body["kind"] == "one_ring"


def test_render_writes_a_png(live_url: str, submitted: dict, tmp_path: Path) -> None:  # type: ignore[type-arg]
    from service.render import decode_png

    out_png = tmp_path / "part.png"
    code, out, err = run(
        "render",
        submitted["cloud_id"],
        "--server",
        live_url,
        "-o",
        str(out_png),
        "--width",
        "160",
        "--height",
        "120",
        "--scale",
        "1",
    )
    assert code == 0, err
    assert out.strip() == str(out_png)
    img = decode_png(out_png.read_bytes())
    assert img.shape == (120, 160, 3) and (img != 255).any()


def test_status_and_similar(live_url: str, submitted: dict) -> None:  # type: ignore[type-arg]
    code, out, _ = run("status", submitted["job_id"], "--server", live_url)
    assert code == 0 and " succeeded " in out
    code, out, err = run("similar", submitted["cloud_id"], "--server", live_url)
    # the similar endpoint arrives with the analysis issue: a table, or "not on this server"
    # (409 when the cloud's analysis is too small for a global descriptor)
    assert code in (0, E.EXIT_NOT_FOUND, E.EXIT_NOT_READY), err
    if code:
        assert err.startswith("hks: error: ") and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    ("args", "code", "says"),
    [
        (["maxima", "cld_00000000000000000000000000"], E.EXIT_NOT_FOUND, "404"),
        (["status", "job_00000000000000000000000000"], E.EXIT_NOT_FOUND, "404"),
    ],
)
def test_errors_are_one_line_with_their_exit_code(
    live_url: str, args: list[str], code: int, says: str
) -> None:
    got, out, err = run(*args, "--server", live_url)
    assert got == code, (out, err)
    assert err.startswith("hks: error: ") and says in err
    assert len(err.strip().splitlines()) == 1 and not out


def test_failed_job_unsupported_file_and_unreachable(live_url: str, tmp_path: Path) -> None:
    tiny = tmp_path / "tiny.ply"
    tiny.write_bytes(ply_bytes(shapes.sphere(10, seed=1)))
    code, _, err = run("submit", str(tiny), "--server", live_url, "--wait", "-q")
    assert code == E.EXIT_JOB_FAILED and "failed" in err, err
    png = tmp_path / "x.ply"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 64)
    code, _, err = run("submit", str(png), "--server", live_url)
    assert code == E.EXIT_BAD_INPUT and "415" in err, err
    code, _, err = run("maxima", "cld_x", "--server", "http://127.0.0.1:9")
    assert code == E.EXIT_UNREACHABLE and err.startswith("hks: error: no answer"), err
    code, _, err = run("submit", str(tiny), "--server", live_url, "--params", "{bad")
    assert code == E.EXIT_USAGE and "--params" in err


def test_analyze_locally(part: Path, tmp_path: Path) -> None:
    out = tmp_path / "part.npz"
    code, stdout, err = run("analyze", str(part), "-o", str(out), *FAST, "--json")
    assert code == 0, err
    info = json.loads(stdout)
    assert info["output"] == str(out) and info["n_times"] == 24
    with np.load(out) as z:
        assert z["signature"].shape == (info["n_points"], 24)
        assert z["points"].shape == (info["n_points"], 3)
        assert np.allclose(z["points"].mean(axis=0), [500.0, 20.0, -3.0], atol=0.1)
    bad = tmp_path / "bad.xyz"
    bad.write_text("1 2 3\n4 5\n")
    code, _, err = run("analyze", str(bad))
    last = err.strip().splitlines()[-1]
    assert code == E.EXIT_BAD_INPUT and last.startswith("hks: error: ") and "line 2" in last


def test_console_script_and_help() -> None:
    exe = shutil.which("hks") or str(Path(__file__).resolve().parents[2] / ".venv/bin/hks")
    r = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "Exit codes:" in r.stdout
    for cmd in ("analyze", "submit", "maxima", "similar", "render"):
        assert cmd in r.stdout
    code, out, _ = run("submit", "--help")
    assert code == 0 and "HKS_API_KEY" in out and "--wait" in out
