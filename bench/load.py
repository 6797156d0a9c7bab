"""Load: concurrent clients uploading clouds and polling their jobs (httpx async, loopback).

``python bench/load.py`` starts a private redis-server, ``--workers`` workers and
the API (uvicorn), then ``--clients`` concurrent clients each upload
``--rounds`` clouds of ``--points`` points and poll their jobs every
``--poll`` seconds until they end.  Prints requests/s, p50/p95/p99 latency
(uploads and polls separately), failures (transport errors and unexpected
statuses), and the queue wait (job ``started_at - created_at``) and time to
result.  Bounded by ``--timeout`` seconds; ``--url`` measures a running
service instead (nothing is started then).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from datetime import datetime
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import httpx  # noqa: E402
import numpy as np  # noqa: E402

from bench.chaos import _ply, _start_api  # noqa: E402
from jobs import redis_server  # noqa: E402


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) * 1000 if xs else float("nan")


def _ts(s: str | None) -> float | None:
    return datetime.fromisoformat(s.replace("Z", "+00:00")).timestamp() if s else None


async def _client(
    i: int,
    c: httpx.AsyncClient,
    args: argparse.Namespace,
    params: dict[str, Any],
    stats: dict[str, Any],
    headers: dict[str, str],
) -> None:
    for k in range(args.rounds):
        data = _ply(10_000 * i + k + 1, args.points)
        t = time.perf_counter()
        try:
            r = await c.post(
                "/v1/clouds",
                files={"file": (f"load-{i}-{k}.ply", data)},
                data={"params": json.dumps(params)},
                headers=headers,
            )
        except httpx.HTTPError as e:
            stats["failures"][type(e).__name__] += 1
            continue
        stats["upload"].append(time.perf_counter() - t)
        if r.status_code != 202:
            stats["failures"][f"upload {r.status_code}"] += 1
            continue
        job_id = r.json()["job_id"]
        while True:
            await asyncio.sleep(args.poll)
            t = time.perf_counter()
            try:
                r = await c.get(f"/v1/jobs/{job_id}", headers=headers)
            except httpx.HTTPError as e:
                stats["failures"][type(e).__name__] += 1
                continue
            stats["poll"].append(time.perf_counter() - t)
            if r.status_code != 200:
                stats["failures"][f"poll {r.status_code}"] += 1
                continue
            job = r.json()
            if job["status"] in ("succeeded", "failed", "canceled"):
                stats["outcomes"][job["status"]] += 1
                created, started, finished = (
                    _ts(job["created_at"]),
                    _ts(job["started_at"]),
                    _ts(job["finished_at"]),
                )
                if created and started:
                    stats["queue_wait"].append(started - created)
                if created and finished:
                    stats["to_result"].append(finished - created)
                break


async def _run(args: argparse.Namespace, base: str) -> dict[str, Any]:
    params = json.loads(args.params)
    stats: dict[str, Any] = {
        "upload": [],
        "poll": [],
        "queue_wait": [],
        "to_result": [],
        "failures": Counter(),
        "outcomes": Counter(),
    }
    headers = {"X-API-Key": args.api_key} if args.api_key else {}
    limits = httpx.Limits(max_connections=args.clients + 5)
    async with httpx.AsyncClient(base_url=base, timeout=120, limits=limits) as c:
        t0 = time.perf_counter()
        tasks = [_client(i, c, args, params, stats, headers) for i in range(args.clients)]
        try:
            await asyncio.wait_for(asyncio.gather(*tasks), timeout=args.timeout)
            timed_out = False
        except TimeoutError:
            timed_out = True
        wall = time.perf_counter() - t0
    n_req = len(stats["upload"]) + len(stats["poll"])
    every = stats["upload"] + stats["poll"]
    return {
        "clients": args.clients,
        "rounds": args.rounds,
        "points": args.points,
        "params": params,
        "wall_s": round(wall, 1),
        "timed_out": timed_out,
        "requests": n_req,
        "requests_per_s": round(n_req / wall, 1),
        "latency_ms": {
            "all": [round(_pct(every, q), 1) for q in (50, 95, 99)],
            "upload": [round(_pct(stats["upload"], q), 1) for q in (50, 95, 99)],
            "poll": [round(_pct(stats["poll"], q), 1) for q in (50, 95, 99)],
        },
        "failures": dict(stats["failures"]),
        "outcomes": dict(stats["outcomes"]),
        "queue_wait_s": [
            round(float(np.percentile(stats["queue_wait"], q)), 2) if stats["queue_wait"] else None
            for q in (50, 95, 100)
        ],
        "to_result_s": [
            round(float(np.percentile(stats["to_result"], q)), 2) if stats["to_result"] else None
            for q in (50, 95, 100)
        ],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--rounds", type=int, default=1, help="clouds each client uploads")
    ap.add_argument("--points", type=int, default=10_000)
    ap.add_argument("--params", default='{"n_eigenpairs": 30, "n_scales": 24}')
    ap.add_argument("--poll", type=float, default=0.5)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("--url", default=None, help="measure this running service instead")
    ap.add_argument("--api-key", default=os.environ.get("HKS_API_KEY"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    procs: list[subprocess.Popen[bytes]] = []
    redis_proc = None
    try:
        if args.url:
            base = args.url
        else:
            root = Path(tempfile.mkdtemp(prefix="hks-load-"))
            redis_proc, url = redis_server.start(root / "redis")
            env = {
                **os.environ,
                "REDIS_URL": url,
                "DATA_DIR": str(root / "data"),
                "WORKER_THREADS": "1",
                # the simulated stations share one address on the open API: one client
                # to admission, whose default bound of 8 uploads in flight they would hit
                "MAX_UPLOADS_IN_FLIGHT_PER_CLIENT": "0",
                "PYTHONUNBUFFERED": "1",
            }
            env.pop("API_KEYS", None)
            env.pop("REQUIRE_API_KEYS", None)
            log = open(root / "procs.log", "ab")  # noqa: SIM115
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-m", "worker.main", "--workers", str(args.workers)],
                    cwd=REPO,
                    env=env,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
            )
            port = redis_server.free_port()
            procs.append(_start_api(port, env, log))
            base = f"http://127.0.0.1:{port}"
        fig = asyncio.run(_run(args, base))
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
        if redis_proc is not None:
            redis_proc.terminate()
            redis_proc.wait(15)
    lat = fig["latency_ms"]
    print(
        f"load: {fig['clients']} clients x {fig['rounds']} cloud(s) of {fig['points']} points, "
        f"{fig['wall_s']} s{' (TIMED OUT)' if fig['timed_out'] else ''}"
    )
    print(f"  requests {fig['requests']}  ({fig['requests_per_s']} req/s)")
    print(f"  latency ms p50/p95/p99: all {lat['all']}  upload {lat['upload']}  poll {lat['poll']}")
    print(f"  failures {fig['failures']}  outcomes {fig['outcomes']}")
    print(
        f"  queue wait s p50/p95/max {fig['queue_wait_s']}  "
        f"upload->result s p50/p95/max {fig['to_result_s']}"
    )
    if args.json:
        args.json.write_text(json.dumps(fig, indent=1))
    ok = not fig["failures"] and not fig["timed_out"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
