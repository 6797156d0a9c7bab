"""Worker scale-out bench: jobs per minute with 1, 2 and 4 workers against one Redis.

    python bench/throughput.py [--workers 1,2,4] [--jobs 12] [--points 5000]

For each worker count it starts a private redis-server, enqueues ``--jobs``
uploads of small clouds through the real app (uniform sphere points, 50
eigenpairs), then starts ``python -m worker.main --workers W --burst`` — the
same supervisor ``make run`` and compose use, which splits the cores between
its workers (BLAS/numba threads = cores / W) — and times it until the queue is
drained.  Prints jobs/minute, the speed-up over one worker and the failures.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from fastapi.testclient import TestClient  # noqa: E402

from hks.io import write_ply  # noqa: E402
from jobs import redis_server  # noqa: E402
from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402
from synthetic import shapes  # noqa: E402


def run(n_workers: int, n_jobs: int, n_points: int) -> dict[str, float]:
    tmp = Path(tempfile.mkdtemp(prefix=f"hks-throughput-{n_workers}-"))
    redis_proc, url = redis_server.start(tmp / "redis")
    try:
        settings = Settings(REDIS_URL=url, DATA_DIR=tmp / "data")
        ids = []
        with TestClient(create_app(settings)) as client:
            for i in range(n_jobs):
                buf = io.BytesIO()
                write_ply(buf, shapes.sphere(n_points, seed=1000 + i))
                r = client.post(
                    "/v1/clouds",
                    files={"file": ("s.ply", buf.getvalue())},
                    data={"params": json.dumps({"n_eigenpairs": 50})},
                )
                r.raise_for_status()
                ids.append(r.json()["job_id"])
            env = {**os.environ, "REDIS_URL": url, "DATA_DIR": str(tmp / "data")}
            t0 = time.perf_counter()
            with open(tmp / "worker.log", "wb") as log:
                subprocess.run(
                    [sys.executable, "-m", "worker.main", "--workers", str(n_workers), "--burst"],
                    cwd=REPO,
                    env=env,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    check=True,
                    timeout=1800,
                )
            seconds = time.perf_counter() - t0
            status = [client.get(f"/v1/jobs/{j}").json()["status"] for j in ids]
    finally:
        redis_proc.terminate()
        redis_proc.wait(timeout=30)
    ok = status.count("succeeded")
    return {
        "seconds": seconds,
        "succeeded": ok,
        "failed": len(status) - ok,
        "per_min": 60.0 * ok / seconds,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", default="1,2,4")
    ap.add_argument("--jobs", type=int, default=12)
    ap.add_argument("--points", type=int, default=5000)
    args = ap.parse_args()
    print(f"{args.jobs} jobs of {args.points} points, {os.cpu_count()} cores")
    head = f"{'workers':>7} {'drain s':>8} {'jobs/min':>9} {'speed-up':>9} {'failed':>7}"
    print(head)
    print("-" * len(head))
    base = None
    for w in (int(x) for x in args.workers.split(",")):
        r = run(w, args.jobs, args.points)
        base = base or r["per_min"]
        print(
            f"{w:>7} {r['seconds']:>8.1f} {r['per_min']:>9.1f} {r['per_min'] / base:>8.2f}x "
            f"{r['failed']:>7}",
            flush=True,
        )


if __name__ == "__main__":
    main()
