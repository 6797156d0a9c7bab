"""The HTTP contract checked by a tool no one here wrote: schemathesis' command line
with *every* check (``st run .../openapi.json --checks all``), as a user runs it.

Against the real app behind uvicorn, a real redis-server and the real workers:
first as anyone would (random ids: the operations on a cloud see 404s), then
with the ids of a real succeeded cloud and its job supplied through the config
(path parameters, and the ``a``/``b`` of ``POST /v1/similarity``), so that the
operations on a cloud are exercised with their real answers.  The rejections
the schema cannot express are allowed, operation by operation, in the
repository's ``schemathesis.toml`` (which says why).  Seeded, so reruns fuzz
the same cases.  About a minute on the 2-core machine.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import uvicorn
from fastapi.testclient import TestClient
from make_corpus import FAST
from service_testkit import MAX_UPLOAD, ply_bytes, wait_job

from service.app import create_app
from service.settings import Settings
from synthetic import shapes

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "schemathesis.toml"
MAX_EXAMPLES = "15"
SEED = "1"


def _st() -> str:
    exe = Path(sys.executable).with_name("st")
    found = str(exe) if exe.exists() else shutil.which("st")
    if found is None:
        pytest.fail("schemathesis' `st` is not installed (the dev extra has it)", pytrace=False)
    return found


@pytest.fixture(scope="module")
def served(env, workers) -> Iterator[tuple[str, object]]:  # type: ignore[no-untyped-def]
    """The real app on a free port (uvicorn in a thread), and the app itself."""
    app = create_app(
        Settings(REDIS_URL=env.redis_url, DATA_DIR=env.data_dir, MAX_UPLOAD_BYTES=MAX_UPLOAD)
    )
    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning", lifespan="on")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            pytest.fail("uvicorn did not start", pytrace=False)
        time.sleep(0.05)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield f"http://127.0.0.1:{port}", app
    finally:
        server.should_exit = True
        thread.join(10)


def st_run(url: str, config: Path, *extra: str) -> str:
    r = subprocess.run(
        [
            _st(),
            "--config-file",
            str(config),
            "run",
            f"{url}/openapi.json",
            "--checks",
            "all",
            "--max-examples",
            MAX_EXAMPLES,
            "--seed",
            SEED,
            "--no-color",
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=config.parent,
    )
    out = r.stdout + r.stderr
    assert r.returncode == 0, f"schemathesis found failures:\n{out[-6000:]}"
    assert "Tested:" in out and " passed" in out, out[-2000:]
    return out


def test_every_check_passes_without_a_cloud(served: tuple[str, object], tmp_path: Path) -> None:
    url, _ = served
    out = st_run(url, CONFIG)
    assert "Selected: 22/22" in out or "Tested: 2" in out, out[-2000:]


def test_every_check_passes_on_a_real_succeeded_cloud(
    served: tuple[str, object],
    env,
    tmp_path: Path,  # type: ignore[no-untyped-def]
) -> None:
    url, app = served
    with TestClient(app) as c:  # type: ignore[arg-type]
        r = c.post(
            "/v1/clouds",
            files={"file": ("f.ply", ply_bytes(shapes.sphere(900, seed=815)))},
            data={"params": json.dumps({**FAST, "n_eigenpairs": 40})},
        )
        assert r.status_code == 202, r.text
        job, _ = wait_job(c, r.json()["job_id"], env=env, timeout=120)
    assert job["status"] == "succeeded", job
    cloud_id, job_id = job["cloud_id"], job["job_id"]
    config = tmp_path / "schemathesis.toml"
    config.write_text(
        CONFIG.read_text()
        + f"""
[dictionaries]
clouds = {{ values = ["{cloud_id}"] }}

[parameters]
"path.cloud_id" = "{cloud_id}"
"path.job_id" = "{job_id}"
"body.a" = {{ dictionary = "clouds" }}
"body.b" = {{ dictionary = "clouds" }}
"""
    )
    # the deletes last, on their own: they would take the cloud from the others.
    # GET .../points is left to the run above and to tests/client/test_contract.py:
    # schemathesis 4.32 cannot read the (valid OpenAPI 3.1) prefixItems of its
    # nested (x, y, z) tuples once the answer is a 200 ("Invalid Schema Object")
    out = st_run(
        url, config, "--exclude-method", "DELETE", "--exclude-path", "/v1/clouds/{cloud_id}/points"
    )
    assert "Missing test data" not in out, "operations that only saw 404s:\n" + out[-3000:]
    st_run(url, config, "--include-method", "DELETE")
