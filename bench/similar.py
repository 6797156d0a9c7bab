"""Bench of ``GET /v1/clouds/{id}/similar`` over a library of 1,000 clouds.

    python bench/similar.py [--clouds 1000] [--requests 300] [--seeds 12]

Starts a private redis-server and uvicorn over real HTTP (no worker).  Running
1,000 analyses would take an hour, so the library is inserted directly through
``jobs/``: ``--seeds`` small clouds of different shapes are analysed here
(1,500 points, 40 eigenpairs) to get real global descriptors, and each of the
1,000 clouds gets one of them jittered (1 % relative noise on every entry, and a
random size), written with ``Records.add`` (cloud + succeeded job, as a worker
leaves them) and ``jobs.library.publish_descriptor``, as the worker does.

Prints p50 / p95 / max of ``GET similar`` (limit 10, global, both scale modes)
over ``--requests`` sequential requests on one keep-alive connection, with
random query clouds, plus the first request after a library change (the API
process rebuilds its cached descriptor matrix then).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
from redis import Redis  # noqa: E402

from api_schemas.jobs import JobStatus  # noqa: E402
from bench._system import wait_ready  # noqa: E402
from hks.descriptors import descriptor_of  # noqa: E402
from hks.pipeline import AnalysisParams, analyze_points  # noqa: E402
from jobs import ids, library, redis_server  # noqa: E402
from jobs.records import CloudRecord, Records, now_iso  # noqa: E402
from synthetic import shapes  # noqa: E402


def _shapes(count: int) -> list[np.ndarray]:
    n = 1500
    makers = [
        lambda s: shapes.cube(n, seed=s),
        lambda s: shapes.sphere(n, seed=s),
        lambda s: shapes.box(n, size=(2.6, 2.0, 0.4), seed=s),
        lambda s: shapes.box(n, size=(3.0, 1.0, 1.0), seed=s),
        lambda s: shapes.torus(n, seed=s),
        lambda s: shapes.box(n, size=(1.5, 1.5, 0.8), seed=s),
    ]
    return [makers[i % len(makers)](100 + i) for i in range(count)]


def _descriptors(count: int) -> list[dict[str, object]]:
    out = []
    for pts in _shapes(count):
        r = analyze_points(pts, AnalysisParams(n_eigenpairs=40, n_scales=10))
        out.append(descriptor_of(r).as_dict())
    return out


def _jitter(d: dict[str, object], rng: np.random.Generator) -> dict[str, object]:
    e = dict(d)
    for k in ("spectrum", "hks"):
        a = np.asarray(e[k], dtype=np.float64)
        e[k] = (a + 0.01 * np.abs(a) * rng.standard_normal(a.shape)).tolist()
    e["log_area"] = float(e["log_area"]) + float(rng.normal(0, 0.2))  # type: ignore[arg-type]
    return e


def _fill(redis: Redis, base: list[dict[str, object]], n: int, seed: int = 0) -> list[str]:
    records = Records(redis)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        cid, jid = ids.new_cloud_id(), ids.new_job_id()
        rec = CloudRecord(
            cloud_id=cid,
            job_id=jid,
            name=f"part-{i:04d}",
            created_at=now_iso(),
            filename=f"part-{i:04d}.ply",
            format="ply",
            size_bytes=0,
            sha256="0" * 64,
            params={},
            summary={"n_points": 1500, "offset": [0.0, 0.0, 0.0]},
        )
        with redis.pipeline() as p:
            records.add(rec, p)
            p.execute()
        records.transition(jid, JobStatus.SUCCEEDED, allowed=(JobStatus.QUEUED,))
        library.publish_descriptor(redis, cid, rec.name, _jitter(base[i % len(base)], rng))
        if i % 50 == 0:
            library.set_labels(redis, cid, [f"family-{i % len(base)}"])
        out.append(cid)
    return out


def _pct(xs: list[float]) -> tuple[float, float, float]:
    a = np.asarray(xs) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 95)), float(a.max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clouds", type=int, default=1000)
    ap.add_argument("--requests", type=int, default=300)
    ap.add_argument("--seeds", type=int, default=12)
    args = ap.parse_args()

    t0 = time.perf_counter()
    base_desc = _descriptors(args.seeds)
    print(f"{args.seeds} real descriptors in {time.perf_counter() - t0:.1f} s", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="hks-bench-similar-"))
    rproc, url = redis_server.start(tmp / "redis")
    redis = Redis.from_url(url)
    port = redis_server.free_port()
    env = {**os.environ, "REDIS_URL": url, "DATA_DIR": str(tmp / "data"), "PYTHONPATH": str(REPO)}
    http = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "uvicorn",
            "--factory",
            "service.app:app_from_env",
            "--port",
            str(port),
            "--log-level",
            "warning",
        ],
        cwd=REPO,
        env=env,
        stdout=open(tmp / "http.log", "wb"),  # noqa: SIM115
        stderr=subprocess.STDOUT,
    )
    try:
        t0 = time.perf_counter()
        cids = _fill(redis, base_desc, args.clouds)
        print(f"{args.clouds} clouds inserted in {time.perf_counter() - t0:.1f} s", flush=True)
        base = f"http://127.0.0.1:{port}"
        wait_ready(base, http)
        rng = np.random.default_rng(1)
        rows = []
        with httpx.Client(base_url=base, timeout=60) as client:
            for si in (False, True):
                # first request after a change: rebuilds the cached matrix
                library.set_labels(redis, cids[1], ["changed"])
                t = time.perf_counter()
                r = client.get(f"/v1/clouds/{cids[0]}/similar", params={"scale_invariant": si})
                first = time.perf_counter() - t
                assert r.status_code == 200, r.text
                assert len(r.json()["results"]) == 10
                lat = []
                for _ in range(args.requests):
                    q = cids[int(rng.integers(len(cids)))]
                    t = time.perf_counter()
                    r = client.get(
                        f"/v1/clouds/{q}/similar",
                        params={"limit": 10, "scale_invariant": si},
                    )
                    lat.append(time.perf_counter() - t)
                    assert r.status_code == 200, r.text
                rows.append((si, first, *_pct(lat)))
        print()
        print(
            f"GET /v1/clouds/{{id}}/similar, library of {args.clouds} clouds, "
            f"{args.requests} requests each, limit=10, mode=global"
        )
        print(
            f"{'scale_invariant':>16} {'rebuild ms':>11} {'p50 ms':>8} {'p95 ms':>8} {'max ms':>8}"
        )
        for si, first, p50, p95, mx in rows:
            print(f"{si!s:>16} {first * 1e3:11.1f} {p50:8.2f} {p95:8.2f} {mx:8.2f}")
    finally:
        http.send_signal(signal.SIGTERM)
        http.wait(10)
        redis.close()
        rproc.terminate()
        rproc.wait(10)


if __name__ == "__main__":
    main()
