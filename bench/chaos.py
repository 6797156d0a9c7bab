"""Chaos soak: jobs submitted while workers are killed at random; nothing may be lost.

``python bench/chaos.py`` starts a private redis-server (AOF), a worker
supervisor and the API (uvicorn) on loopback, submits ``--jobs`` small clouds
over HTTP, and meanwhile a killer SIGKILLs, every ``--kill-every`` seconds on
average, either the work-horse of a running job or the whole worker running
it (the supervisor starts a new worker; the job is found abandoned and
retried).  Then it waits for every accepted job to end and prints:

* accepted, succeeded, failed (by reason), lost (accepted, but no record or
  not ended when the drain deadline passes: must be 0), run twice (jobs with
  more than one attempt), time to drain (last submission to last job ending),
* and it checks that every succeeded cloud's stored results are whole.

Bounded: ``--jobs`` and ``--drain-timeout`` cap it; the exit status is 1 when
anything was lost or a result is incomplete.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import httpx  # noqa: E402
import numpy as np  # noqa: E402

from hks.io import write_ply  # noqa: E402
from jobs import keys, redis_server  # noqa: E402
from service.run import api_command  # noqa: E402

PARAMS = {"n_eigenpairs": 10, "n_scales": 8, "n_neighbors": 16}


def _ply(seed: int, n: int) -> bytes:
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    buf = io.BytesIO()
    write_ply(buf, p * (1 + 0.1 * rng.random()))
    return buf.getvalue()


def _start_api(port: int, env: dict[str, str], log: Any) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen(
        api_command("127.0.0.1", port),
        cwd=REPO,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the API did not start")


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(x) for x in f.read().split()]
    except OSError:
        return []


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--jobs", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--points", type=int, default=400)
    ap.add_argument("--kill-every", type=float, default=2.0, help="mean seconds between kills")
    ap.add_argument("--retries", type=int, default=3, help="JOB_RETRIES of the service")
    ap.add_argument("--drain-timeout", type=float, default=600.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    rnd = random.Random(args.seed)

    root = Path(tempfile.mkdtemp(prefix="hks-chaos-"))
    data_dir = root / "data"
    redis_proc, url = redis_server.start(root / "redis")
    from redis import Redis

    r = Redis.from_url(url)
    env = {
        **os.environ,
        "REDIS_URL": url,
        "DATA_DIR": str(data_dir),
        "JOB_RETRIES": str(args.retries),
        "WORKER_MAINTENANCE_S": "2",
        "WORKER_MONITOR_S": "1",
        "WORKER_HEARTBEAT_SLACK_S": "5",
        "WORKER_THREADS": "1",
        "MAX_ACTIVE_JOBS_PER_CLIENT": "0",
        "PYTHONUNBUFFERED": "1",
    }
    env.pop("API_KEYS", None)
    env.pop("REQUIRE_API_KEYS", None)
    wlog = open(root / "workers.log", "ab")  # noqa: SIM115
    alog = open(root / "api.log", "ab")  # noqa: SIM115
    sup = subprocess.Popen(
        [sys.executable, "-m", "worker.main", "--workers", str(args.workers), "--grace", "2"],
        cwd=REPO,
        env=env,
        stdout=wlog,
        stderr=subprocess.STDOUT,
    )
    port = redis_server.free_port()
    api = _start_api(port, env, alog)
    accepted: list[dict[str, Any]] = []
    refused: Counter[str] = Counter()
    kills: Counter[str] = Counter()
    stop_killing = threading.Event()

    def killer() -> None:
        while not stop_killing.wait(rnd.expovariate(1.0 / args.kill_every)):
            running = []
            for a in accepted[-200:]:
                h = r.hmget(keys.job(a["job_id"]), "status", "pid")
                if h[0] == b"running" and h[1]:
                    running.append(int(h[1]))
            if not running:
                continue
            horse = rnd.choice(running)
            try:
                if rnd.random() < 0.6:
                    os.kill(horse, signal.SIGKILL)
                    kills["work-horse"] += 1
                else:
                    with open(f"/proc/{horse}/stat") as f:
                        worker = int(f.read().rsplit(")", 1)[1].split()[1])
                    if worker not in _children(sup.pid):
                        continue
                    os.kill(worker, signal.SIGKILL)  # the worker first, then its horse
                    os.kill(horse, signal.SIGKILL)
                    kills["whole worker"] += 1
            except (ProcessLookupError, FileNotFoundError, ValueError):
                pass

    kt = threading.Thread(target=killer, daemon=True)
    t0 = time.monotonic()
    kt.start()
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as c:
            for i in range(args.jobs):
                resp = c.post(
                    "/v1/clouds",
                    files={"file": (f"c{i}.ply", _ply(args.seed * 100_000 + i, args.points))},
                    data={"params": json.dumps(PARAMS), "name": f"chaos-{i}"},
                    headers={"Idempotency-Key": f"chaos-{args.seed}-{i}"},
                )
                if resp.status_code == 202:
                    accepted.append(resp.json())
                else:
                    refused[str(resp.status_code)] += 1
        t_submitted = time.monotonic()
        # keep killing while the backlog drains, then let the last ones finish
        deadline = t_submitted + args.drain_timeout
        terminal = {b"succeeded", b"failed", b"canceled"}
        pending = {a["job_id"] for a in accepted}
        while pending and time.monotonic() < deadline:
            if len(pending) < max(3, args.jobs // 20):
                stop_killing.set()
            with r.pipeline(transaction=False) as p:
                for j in pending:
                    p.hget(keys.job(j), "status")
                st = p.execute()
            pending = {j for j, s in zip(pending, st, strict=True) if s not in terminal}
            time.sleep(0.5)
        t_drained = time.monotonic()
        stop_killing.set()

        outcomes: Counter[str] = Counter()
        reasons: Counter[str] = Counter()
        lost: list[tuple[str, str | None]] = []
        incomplete: list[tuple[str, str]] = []
        twice = 0
        for a in accepted:
            raw: dict[bytes, bytes] = r.hgetall(keys.job(a["job_id"]))  # type: ignore[assignment]
            h = {k.decode(): v.decode() for k, v in raw.items()}
            status = h.get("status")
            if status not in ("succeeded", "failed", "canceled"):
                lost.append((a["job_id"], status))
                continue
            outcomes[status] += 1
            if int(h.get("attempts") or 0) > 1:
                twice += 1
            if status == "failed":
                reasons[h.get("error_code") or "?"] += 1
            if status == "succeeded":
                bad = _check_results(data_dir, a["cloud_id"])
                if bad:
                    incomplete.append((a["cloud_id"], bad))
        figures = {
            "jobs": args.jobs,
            "workers": args.workers,
            "points": args.points,
            "kills": dict(kills),
            "accepted": len(accepted),
            "refused": dict(refused),
            "succeeded": outcomes["succeeded"],
            "failed": outcomes["failed"],
            "failed_reasons": dict(reasons),
            "lost": len(lost),
            "run_twice": twice,
            "incomplete_results": len(incomplete),
            "submit_s": round(t_submitted - t0, 1),
            "drain_s": round(t_drained - t_submitted, 1),
            "supervisor_alive": sup.poll() is None,
        }
    finally:
        stop_killing.set()
        for proc in (api, sup):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(30)
                except subprocess.TimeoutExpired:
                    proc.kill()
        redis_proc.terminate()
        redis_proc.wait(15)
        wlog.close()
        alog.close()
    print(
        f"chaos: {figures['jobs']} jobs of {args.points} points, {args.workers} workers, "
        f"kills {dict(kills)}"
    )
    print(f"  accepted {figures['accepted']}  refused {figures['refused']}")
    print(f"  succeeded {figures['succeeded']}  failed {figures['failed']} {dict(reasons)}")
    print(f"  lost {figures['lost']}  run twice {twice}  incomplete results {len(incomplete)}")
    print(f"  submit {figures['submit_s']} s, drain {figures['drain_s']} s; logs in {root}")
    if lost:
        print(f"  LOST: {lost[:10]}")
    if incomplete:
        print(f"  INCOMPLETE: {incomplete[:10]}")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1))
    return 1 if lost or incomplete or not figures["supervisor_alive"] else 0


def _check_results(data_dir: Path, cloud_id: str) -> str | None:
    d = data_dir / "clouds" / cloud_id
    res = d / "results"
    if not res.is_dir():
        return "no results"
    if list(d.glob(".results-*")):
        return "staging left behind"
    try:
        pts = np.load(res / "points.npy", mmap_mode="r")
        sig = np.load(res / "signature.npy", mmap_mode="r")
        times = np.load(res / "times.npy", mmap_mode="r")
    except Exception as e:
        return f"unreadable: {e}"
    if sig.shape != (pts.shape[0], times.shape[0]):
        return f"shapes {pts.shape} {sig.shape}"
    return None


if __name__ == "__main__":
    sys.exit(main())
