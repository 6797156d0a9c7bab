"""Make the README's viewer screenshot: ``.venv/bin/python tests/viewer/screenshot.py``.

Starts a private redis-server, one worker and the API (as ``make run`` does,
in a temporary directory), uploads a part (a small cube on a big one, 20 000
points, the seed paper's Figure 1) with the Python client, waits for the
analysis, and has headless Chromium screenshot the viewer at one scale.
Writes ``docs/img/viewer.png`` (or the path given) and ``docs/img/render.png``
(the service's own ``render.png`` of the same cloud).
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

import uvicorn  # noqa: E402
from headless_chromium import FLAGS as CHROMIUM_FLAGS  # noqa: E402
from redis import Redis  # noqa: E402
from rq import Worker  # noqa: E402

from hks.io import write_ply  # noqa: E402
from hks_client import HKSClient  # noqa: E402
from jobs import redis_server  # noqa: E402
from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402
from synthetic import parts  # noqa: E402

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
        view = (
            f"{base}/v1/clouds/{created.cloud_id}/view"
            f"?scale={args.scale}&rotate=0&azimuth=35&elevation=25"
        )
        with tempfile.TemporaryDirectory() as profile:
            subprocess.run(
                [
                    chromium,
                    *FLAGS,
                    f"--user-data-dir={profile}",
                    "--window-size=820,600",
                    f"--screenshot={out}",
                    view,
                ],
                check=True,
                capture_output=True,
                timeout=180,
            )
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


if __name__ == "__main__":
    raise SystemExit(main())
