"""Make the README's pictures: ``.venv/bin/python tests/viewer/screenshot.py``.

Starts a private redis-server, one worker and the API (as ``make run`` does,
in a temporary directory), uploads a part (a small cube on a big one, 20 000
points, the seed paper's Figure 1) with the Python client, waits for the
analysis, and has headless Chromium screenshot the viewer at one scale.
Writes ``docs/img/viewer.png`` (or the path given) and ``docs/img/render.png``
(the service's own ``render.png`` of the same cloud).  Then uploads a
reference part (an asymmetric bracket, 12 000 points) and a noisy single-view
scan of it in another pose with a bump of 1 % of its diagonal, and writes
``docs/img/viewer-match.png`` (the viewer's match view: the scan on the part,
coloured by its deviation) and ``docs/img/render-compare.png``
(``render.png?compare=``).
"""

from __future__ import annotations

import argparse
import io
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import uvicorn  # noqa: E402
from headless_chromium import FLAGS as CHROMIUM_FLAGS  # noqa: E402
from redis import Redis  # noqa: E402
from rq import Worker  # noqa: E402

from hks.io import write_ply  # noqa: E402
from hks_client import HKSClient  # noqa: E402
from jobs import redis_server  # noqa: E402
from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402
from synthetic import parts, scans  # noqa: E402
from synthetic.meshes import add_bump, bracket, sample_mesh  # noqa: E402

FLAGS = [*CHROMIUM_FLAGS, "--virtual-time-budget=20000"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("output", nargs="?", default=str(REPO / "docs/img/viewer.png"))
    ap.add_argument("--scale", type=int, default=12, help="slider position (scale index)")
    args = ap.parse_args()
    chromium = shutil.which("chromium") or sys.exit("chromium is not installed (make setup)")
    root = Path(tempfile.mkdtemp(prefix="hks-screenshot-"))
    redis_proc, url = redis_server.start(root / "redis")
    env = {**os.environ, "REDIS_URL": url, "DATA_DIR": str(root / "data"), "WORKERS": "1"}
    worker = subprocess.Popen(
        [sys.executable, "-m", "worker.main", "--workers", "1"],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    server = uvicorn.Server(
        uvicorn.Config(
            create_app(Settings(REDIS_URL=url, DATA_DIR=root / "data")),
            host="127.0.0.1",
            port=0,
            log_level="warning",
        )
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        r = Redis.from_url(url)
        while Worker.count(connection=r) < 1 or not server.started:
            time.sleep(0.1)
        base = f"http://127.0.0.1:{server.servers[0].sockets[0].getsockname()[1]}"
        part = parts.union_of_cubes(20000, fillet_radius=0.1, seed=1).points
        buf = io.BytesIO()
        write_ply(buf, part)
        with HKSClient(base) as c:
            created = c.upload(
                buf.getvalue(),
                filename="part.ply",
                name="union of cubes, 20k points",
                params={"n_eigenpairs": 60, "n_scales": 24},
            )
            c.wait(created.job_id, timeout=600)
            out = Path(args.output)
            out.parent.mkdir(parents=True, exist_ok=True)
            png = c.render_png(created.cloud_id, scale=args.scale, width=480, height=360)
            (out.parent / "render.png").write_bytes(png)
            ref_id, scan_id = _match_pair(c)
            png = c.render_png(scan_id, compare=ref_id, width=480, height=360, azimuth=20)
            (out.parent / "render-compare.png").write_bytes(png)
        view = (
            f"{base}/v1/clouds/{created.cloud_id}/view"
            f"?scale={args.scale}&rotate=0&azimuth=35&elevation=25"
        )
        _screenshot(chromium, view, out)
        match = (
            f"{base}/v1/clouds/{scan_id}/view"
            f"?match={ref_id}&deviation=1&rotate=0&azimuth=-50&elevation=30"
        )
        _screenshot(chromium, match, out.parent / "viewer-match.png")
        print(out)
        return 0
    finally:
        server.should_exit = True
        thread.join(10)
        worker.send_signal(signal.SIGTERM)
        worker.wait(30)
        redis_proc.terminate()
        redis_proc.wait(10)
        shutil.rmtree(root, ignore_errors=True)


def _screenshot(chromium: str, url: str, path: Path) -> None:
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run(
            [
                chromium,
                *FLAGS,
                f"--user-data-dir={profile}",
                "--window-size=820,640",
                f"--screenshot={path}",
                url,
            ],
            check=True,
            capture_output=True,
            timeout=180,
        )


def _match_pair(c: HKSClient) -> tuple[str, str]:
    """Upload the bracket (the reference) and a posed, noisy scan of it with a bump."""
    V, F = bracket()
    diag = float(np.linalg.norm(np.ptp(V, axis=0)))
    ref, _ = sample_mesh(V, F, 12000, seed=1)
    pts, nrm = sample_mesh(V, F, 12000, seed=2)
    pts = pts + np.random.default_rng(3).normal(0, 0.002 * diag, pts.shape)
    pts = add_bump(pts, nrm, np.array([1.75, 0.0, 0.25]), 0.4, 0.01 * diag)
    # what a scanner sees from one side (front-facing points only): the part shows grey
    # around it in the match view
    view = np.array([0.5, -1.0, 0.7])
    pts = pts[nrm @ (view / np.linalg.norm(view)) > 0.2]
    pts = pts @ scans.random_rotation(4).T + [40.0, -12.0, 7.0]
    ids = []
    for name, p in (("bracket", ref), ("bracket, one view, bump of 1 %", pts)):
        buf = io.BytesIO()
        write_ply(buf, p)
        created = c.upload(
            buf.getvalue(),
            filename="part.ply",
            name=name,
            params={"n_eigenpairs": 40, "n_scales": 24},
        )
        c.wait(created.job_id, timeout=600)
        ids.append(created.cloud_id)
    return ids[0], ids[1]


if __name__ == "__main__":
    raise SystemExit(main())
