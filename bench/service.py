"""Service bench: what the HTTP service and the queue add to the pipeline, and query latency.

    python bench/service.py [--sizes 10000,100000] [--requests 200]

Starts the whole system on this machine (a private redis-server, one worker,
uvicorn over real HTTP, as ``make run`` does), then for each N (uniform points
on the unit sphere, default analysis parameters):

* ``pipeline s``: ``hks.pipeline.analyze_file`` on the same PLY in this
  process, with the worker's thread settings;
* ``upload->succeeded s``: from the start of the POST to the first poll that
  sees ``succeeded`` (polling every 20 ms), and the difference (the service's
  overhead: upload, queue, fork, storing, maxima at every scale, polling);
* p50 / p95 / max latency of ``GET .../maxima`` and ``GET .../signature?scales=0``
  over ``--requests`` sequential requests on one keep-alive connection.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# one worker gets every core, as worker.main would give it; set before numpy loads
from worker.main import set_thread_env, threads_per_worker  # noqa: E402

THREADS = threads_per_worker(1)
set_thread_env(THREADS)

import httpx  # noqa: E402
import numpy as np  # noqa: E402

from bench._system import running_system  # noqa: E402
from hks.io import write_ply  # noqa: E402
from hks.pipeline import analyze_file  # noqa: E402
from synthetic import shapes  # noqa: E402


def _percentiles(ms: list[float]) -> tuple[float, float, float]:
    a = np.asarray(ms)
    return float(np.percentile(a, 50)), float(np.percentile(a, 95)), float(a.max())


def main() -> int:
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # so `finally` stops the children
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="10000,100000")
    ap.add_argument("--requests", type=int, default=200)
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]

    tmp = Path(tempfile.mkdtemp(prefix="hks-bench-"))
    rows = []
    with running_system(tmp) as base, httpx.Client(base_url=base, timeout=600) as client:
        for n in sizes:
            path = tmp / f"sphere-{n}.ply"
            write_ply(path, shapes.sphere(n, seed=0))
            t0 = time.perf_counter()
            analyze_file(str(path))
            pipeline_s = time.perf_counter() - t0

            t0 = time.perf_counter()
            with open(path, "rb") as f:
                r = client.post("/v1/clouds", files={"file": (path.name, f)})
            r.raise_for_status()
            job_url, cloud_id = r.headers["location"], r.json()["cloud_id"]
            while (job := client.get(job_url).json())["status"] not in (
                "succeeded",
                "failed",
                "canceled",
            ):
                time.sleep(0.02)
            service_s = time.perf_counter() - t0
            if job["status"] != "succeeded":
                raise RuntimeError(f"job {job}: see {tmp / 'worker.log'}")

            wt = client.get(f"/v1/clouds/{cloud_id}").json()["extra"]["worker_timings"]
            lat: dict[str, list[float]] = {"maxima": [], "signature?scales=0": []}
            for what in lat:
                for _ in range(args.requests):
                    t1 = time.perf_counter()
                    client.get(f"/v1/clouds/{cloud_id}/{what}").raise_for_status()
                    lat[what].append((time.perf_counter() - t1) * 1e3)
            rows.append(
                {
                    "n": n,
                    "pipeline_s": pipeline_s,
                    "service_s": service_s,
                    "in_job": wt,
                    **{k: _percentiles(v) for k, v in lat.items()},
                }
            )

    print(
        f"hks-service bench: {os.cpu_count()} cores, 1 worker x {THREADS} threads, default "
        f"params (100 eigenpairs, 100 scales), {args.requests} sequential requests each"
    )
    print(
        "upload->succeeded = POST start to the first poll that sees succeeded.  Inside the "
        "job: the pipeline, the maxima at every scale, storing;\n'rest' = upload, queue, "
        "fork, records, polling."
    )
    print(
        f"{'N':>7} {'pipeline s':>10} {'upload->succeeded s':>19} "
        f"{'in job: pipeline / maxima / store s':>36} {'rest s':>7}"
    )
    for r in rows:
        w = r["in_job"]
        rest = r["service_s"] - w["pipeline_s"] - w["features_s"] - w["storing_s"]
        print(
            f"{r['n']:>7} {r['pipeline_s']:>10.2f} {r['service_s']:>19.2f} "
            f"{w['pipeline_s']:>20.2f} / {w['features_s']:>5.2f} / {w['storing_s']:>5.2f} "
            f"{rest:>7.2f}"
        )
    print(
        f"{'N':>7} {'GET maxima p50/p95/max ms':>27} {'GET signature?scales=0 p50/p95/max ms':>40}"
    )
    for r in rows:
        m, s = r["maxima"], r["signature?scales=0"]
        print(
            f"{r['n']:>7} {m[0]:>11.1f} /{m[1]:>6.1f} /{m[2]:>6.1f} "
            f"{s[0]:>23.1f} /{s[1]:>6.1f} /{s[2]:>6.1f}"
        )
    out = REPO / "bench" / "out"
    out.mkdir(exist_ok=True)
    (out / "service.json").write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
