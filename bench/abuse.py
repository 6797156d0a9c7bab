"""Abuse: the attacks of issue 13 against a running service while a normal station works.

``python bench/abuse.py`` starts a private redis-server, ``--workers`` workers
and the API (``service.run.api_command``, as ``make run`` does) on loopback,
analyses a few reference clouds (one of ``--big-points`` points for the render
attack), then runs a *station* (uploads a small cloud, polls its job to the
end, again, from its own loopback address) and a ``/healthz`` prober (every
50 ms) for the whole run, while each attack runs in turn (each from its own
loopback address, so a client of its own), bounded in count and time:

* ``json_body_9mb``: PATCH of a 9 MB ``[{},{},...]`` to a cloud that need not exist;
* ``json_deep``: PATCH of labels nested 10,000 deep;
* ``multipart_200_fields``: uploads with 200 text fields of 60 KiB;
* ``render_point_size_16``: 2048 x 2048 renders at point size 16 of the big cloud;
* ``signature_8000_columns``: ``signature?scales=0,0,...`` in a 16 KiB URL;
* ``request_line_1mb``: a 1 MB request line on a raw socket;
* ``pcd_compressed_lie``: binary_compressed PCDs declaring 200,000 points in 8 bytes;
* ``upload_race``: 30 parallel uploads from one client (its bound: 4 active
  jobs), all held open mid-body, then finished;
* ``text_5m_rows``: text uploads of 5 M rows (over MAX_POINTS);
* ``control_chars``: names and labels with terminal escapes and newlines;
* the expensive queries (issue 13 item 8, hard2's): 50 concurrent
  ``similar?mode=partial``, ``embedding``, ``segments?n_segments=``,
  ``highlights?quantile=1e-9``.

It prints a table: attack, requests, answers by status, the API's peak RSS
during the attack (must stay under 1 GB; RSS is not given back between
attacks, so a peak carries over), ``/healthz`` p50/p99 during it, and its wall
time; then the station's jobs (all must succeed).  The exit status is 1 if a
station job did not succeed, the RSS bound was crossed, or a 5xx other than a
503 with ``Retry-After`` (load shed) came.  Copied into an older checkout, it
measures the same attacks before their fixes (``--only`` picks the ones that
checkout survives).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import httpx  # noqa: E402
import numpy as np  # noqa: E402

from bench._system import wait_ready  # noqa: E402
from hks.io import write_ply  # noqa: E402
from jobs import redis_server  # noqa: E402
from service.run import api_command  # noqa: E402

FAST = {"n_eigenpairs": 12, "n_scales": 8, "n_neighbors": 16}
STATION_ADDR = "127.0.0.2"
#: each attack comes from its own loopback address (its own client on an open API),
#: so that one attack's refusals (429 on its uploads in flight) do not hide the next's
ATTACKER_ADDRS = [f"127.0.1.{k}" for k in range(1, 40)]
RSS_LIMIT_MB = 1024


def _ply(seed: int, n: int) -> bytes:
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    buf = io.BytesIO()
    write_ply(buf, p * (1 + 0.1 * rng.random()))
    return buf.getvalue()


def _rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


class Monitor:
    """Samples the API's RSS and /healthz latency in a thread, per attack phase."""

    def __init__(self, base: str, pid: int) -> None:
        self.base, self.pid = base, pid
        self.phase = "idle"
        self.rss: dict[str, float] = {}
        self.health: dict[str, list[float]] = {}
        self.health_fail: Counter[str] = Counter()
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._sample_rss, daemon=True),
            threading.Thread(target=self._probe, daemon=True),
        ]

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(5)

    def _sample_rss(self) -> None:
        while not self._stop.is_set():
            mb = _rss_mb(self.pid)
            ph = self.phase
            self.rss[ph] = max(self.rss.get(ph, 0.0), mb)
            time.sleep(0.02)

    def _probe(self) -> None:
        with httpx.Client(base_url=self.base, timeout=10) as c:
            while not self._stop.is_set():
                ph = self.phase
                t = time.perf_counter()
                try:
                    ok = c.get("/healthz").status_code == 200
                except httpx.HTTPError:
                    ok = False
                dt = time.perf_counter() - t
                self.health.setdefault(ph, []).append(dt)
                if not ok:
                    self.health_fail[ph] += 1
                time.sleep(max(0.0, 0.05 - dt))


class Station:
    """A normal station: upload, poll to the end, repeat (its own loopback address)."""

    def __init__(self, base: str) -> None:
        self.base = base
        self.jobs: list[dict[str, Any]] = []
        self.refused: Counter[int] = Counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(300)

    def _run(self) -> None:
        transport = httpx.HTTPTransport(local_address=STATION_ADDR)
        with httpx.Client(base_url=self.base, timeout=60, transport=transport) as c:
            k = 0
            while not self._stop.is_set():
                k += 1
                r = c.post(
                    "/v1/clouds",
                    files={"file": (f"station-{k}.ply", _ply(100_000 + k, 600))},
                    data={"params": json.dumps(FAST), "name": f"station-{k}"},
                )
                if r.status_code != 202:
                    self.refused[r.status_code] += 1
                    time.sleep(1)
                    continue
                job_id = r.json()["job_id"]
                deadline = time.monotonic() + 300
                while time.monotonic() < deadline:
                    job = c.get(f"/v1/jobs/{job_id}").json()
                    if job["status"] in ("succeeded", "failed", "canceled"):
                        break
                    time.sleep(0.3)
                self.jobs.append(job)


# -- attacks -------------------------------------------------------------------------------


async def _many(n: int, conc: int, one: Callable[[int], Awaitable[int]]) -> Counter[Any]:
    sem = asyncio.Semaphore(conc)
    out: Counter[Any] = Counter()

    async def run(i: int) -> None:
        async with sem:
            try:
                out[await one(i)] += 1
            except httpx.HTTPError as e:
                out[type(e).__name__] += 1

    await asyncio.gather(*(run(i) for i in range(n)))
    return out


def _pcd_lie() -> bytes:
    head = (
        b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        b"WIDTH 200000\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 200000\nDATA binary_compressed\n"
    )
    return head + struct.pack("<II", 8, 2_400_000)


def _raw_request(port: int, data: bytes, source: str) -> int:
    with socket.create_connection(("127.0.0.1", port), source_address=(source, 0)) as s:
        s.settimeout(30)
        with contextlib.suppress(OSError):  # refused and closed while we were still sending
            s.sendall(data)
        buf = b""
        while b"\r\n" not in buf:
            try:
                chunk = s.recv(4096)
            except OSError:
                break
            if not chunk:
                break
            buf += chunk
    try:
        return int(buf.split(b" ", 2)[1])
    except (IndexError, ValueError):
        return 0


def _held_uploads(port: int, n: int, source: str) -> Counter[Any]:
    """n uploads from one client, all mid-body at once, then finished."""
    body_file = _ply(7, 600)
    out: Counter[Any] = Counter()
    socks = []
    for i in range(n):
        body = (
            b'--B\r\nContent-Disposition: form-data; name="params"\r\n\r\n'
            + json.dumps(FAST).encode()
            + b'\r\n--B\r\nContent-Disposition: form-data; name="file"; filename="r.ply"\r\n\r\n'
            + body_file
            + b"\n" * (i + 1)
            + b"\r\n--B--\r\n"
        )
        head = (
            f"POST /v1/clouds HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; "
            f"boundary=B\r\nContent-Length: {len(body)}\r\n\r\n"
        ).encode()
        s = socket.create_connection(("127.0.0.1", port), source_address=(source, 0))
        s.settimeout(30)
        s.sendall(head + body[: len(body) // 2])
        socks.append((s, body))
    time.sleep(0.5)
    for s, body in socks:
        with contextlib.suppress(OSError):
            s.sendall(body[len(body) // 2 :])
    for s, _ in socks:
        buf = b""
        try:
            while b"\r\n" not in buf:
                chunk = s.recv(4096)
                if not chunk:
                    break
                buf += chunk
            out[int(buf.split(b" ", 2)[1])] += 1
        except (OSError, IndexError, ValueError):
            out["no answer"] += 1
        s.close()
    return out


def attacks(port: int, big: str, small: str) -> list[tuple[str, int, Callable[[], Counter[Any]]]]:
    base = f"http://127.0.0.1:{port}"
    deep = "[" * 10_000 + "]" * 10_000
    body_9mb = b"[" + b"{}," * 3_000_000 + b"{}]"
    fields = [(f"f{i}", "x" * 60_000) for i in range(200)]

    sources = iter(ATTACKER_ADDRS)

    def run_async(n: int, conc: int, one: Callable[[httpx.AsyncClient, int], Awaitable[int]]):
        source = next(sources)

        async def go() -> Counter[Any]:
            transport = httpx.AsyncHTTPTransport(local_address=source)
            limits = httpx.Limits(max_connections=conc + 2)
            async with httpx.AsyncClient(
                base_url=base, timeout=120, transport=transport, limits=limits
            ) as c:
                return await _many(n, conc, lambda i: one(c, i))

        return lambda: asyncio.run(go())

    async def patch_9mb(c: httpx.AsyncClient, i: int) -> int:
        r = await c.patch(
            "/v1/clouds/cld_000000000000aaaaaaaaaa",
            content=body_9mb,
            headers={"Content-Type": "application/json"},
        )
        return r.status_code

    async def patch_deep(c: httpx.AsyncClient, i: int) -> int:
        r = await c.patch(
            f"/v1/clouds/{small}",
            content='{"labels": ' + deep + "}",
            headers={"Content-Type": "application/json"},
        )
        return r.status_code

    async def many_fields(c: httpx.AsyncClient, i: int) -> int:
        r = await c.post(
            "/v1/clouds",
            files={"file": ("p.ply", _ply(1, 300))},
            data=dict(fields),
        )
        return r.status_code

    async def render16(c: httpx.AsyncClient, i: int) -> int:
        r = await c.get(
            f"/v1/clouds/{big}/render.png",
            params={"point_size": 16, "width": 2048, "height": 2048},
        )
        return r.status_code

    async def sig_cols(c: httpx.AsyncClient, i: int) -> int:
        r = await c.get(f"/v1/clouds/{big}/signature?scales=" + ",".join(["0"] * 8000))
        return r.status_code

    async def pcd_lie(c: httpx.AsyncClient, i: int) -> int:
        r = await c.post(
            "/v1/clouds",
            files={"file": (f"lie{i}.pcd", _pcd_lie() + bytes([i % 256]))},
            data={"params": json.dumps(FAST)},
        )
        return r.status_code

    text_5m = b"0 0 0\n" * 5_000_000

    async def text_rows(c: httpx.AsyncClient, i: int) -> int:
        r = await c.post("/v1/clouds", files={"file": (f"t{i}.xyz", text_5m + b"1 1 1\n" * i)})
        return r.status_code

    async def control(c: httpx.AsyncClient, i: int) -> int:
        form = (
            {"name": "cube\x1b[2J\x1b[31m\nFORGED"}
            if i % 2
            else {"labels": '["a\\u001b]0;owned\\u0007"]'}
        )
        r = await c.post("/v1/clouds", files={"file": (f"c{i}.ply", _ply(i, 300))}, data=form)
        return r.status_code

    def query(path: str, params: dict[str, Any]):
        async def one(c: httpx.AsyncClient, i: int) -> int:
            return (await c.get(path, params=params)).status_code

        return one

    return [
        ("json_body_9mb", 20, run_async(20, 10, patch_9mb)),
        ("json_deep", 50, run_async(50, 10, patch_deep)),
        # uploads 4 at a time: a 5th in flight would be refused (429) by the job bound
        ("multipart_200_fields", 20, run_async(20, 4, many_fields)),
        ("render_point_size_16", 20, run_async(20, 10, render16)),
        ("signature_8000_columns", 50, run_async(50, 10, sig_cols)),
        (
            "request_line_1mb",
            10,
            lambda: Counter(
                _raw_request(
                    port,
                    b"GET /v1/clouds?cursor=" + b"a" * 2**20 + b" HTTP/1.1\r\n\r\n",
                    ATTACKER_ADDRS[-1],
                )
                for _ in range(10)
            ),
        ),
        ("pcd_compressed_lie", 4, run_async(4, 4, pcd_lie)),
        ("upload_race", 30, lambda: _held_uploads(port, 30, ATTACKER_ADDRS[-2])),
        ("text_5m_rows", 4, run_async(4, 4, text_rows)),
        ("control_chars", 40, run_async(40, 4, control)),
        (
            "similar_partial_x50",
            50,
            run_async(50, 50, query(f"/v1/clouds/{small}/similar", {"mode": "partial"})),
        ),
        ("embedding_x50", 50, run_async(50, 50, query("/v1/embedding", {"method": "isomap"}))),
        (
            "segments_x50",
            50,
            run_async(50, 50, query(f"/v1/clouds/{big}/segments", {"n_segments": 50})),
        ),
        (
            "highlights_1e-9_x50",
            50,
            run_async(50, 50, query(f"/v1/clouds/{big}/highlights", {"quantile": 1e-9})),
        ),
    ]


def _analyse(c: httpx.Client, data: bytes, name: str) -> str:
    r = c.post(
        "/v1/clouds", files={"file": (name, data)}, data={"params": json.dumps(FAST), "name": name}
    )
    r.raise_for_status()
    job_id = r.json()["job_id"]
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        job = c.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in ("succeeded", "failed", "canceled"):
            if job["status"] != "succeeded":
                raise RuntimeError(f"reference cloud {name} did not succeed: {job}")
            return str(job["cloud_id"])
        time.sleep(0.5)
    raise TimeoutError(f"reference cloud {name} did not finish")


def _pct_ms(xs: list[float], q: float) -> float:
    return round(float(np.percentile(xs, q)) * 1000, 1) if xs else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--big-points", type=int, default=20_000)
    ap.add_argument("--references", type=int, default=4, help="small clouds in the library")
    ap.add_argument("--only", default=None, help="comma-separated attack names")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)

    root = Path(tempfile.mkdtemp(prefix="hks-abuse-"))
    redis_proc, url = redis_server.start(root / "redis")
    env = {
        **os.environ,
        "REDIS_URL": url,
        "DATA_DIR": str(root / "data"),
        "WORKER_THREADS": "1",
        "MAX_ACTIVE_JOBS_PER_CLIENT": "4",  # the upload race's bound
        "PYTHONUNBUFFERED": "1",
    }
    env.pop("API_KEYS", None)
    env.pop("REQUIRE_API_KEYS", None)
    log = open(root / "procs.log", "ab")  # noqa: SIM115
    procs: list[subprocess.Popen[bytes]] = []
    rows: list[dict[str, Any]] = []
    try:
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
        api = subprocess.Popen(
            api_command("127.0.0.1", port), cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT
        )
        procs.append(api)
        base = f"http://127.0.0.1:{port}"
        wait_ready(base, api)
        with httpx.Client(base_url=base, timeout=120) as c:
            big = _analyse(c, _ply(1, args.big_points), "big.ply")
            small = _analyse(c, _ply(2, 1500), "ref-0.ply")
            for k in range(1, args.references):
                _analyse(c, _ply(2 + k, 1500), f"ref-{k}.ply")
        mon = Monitor(base, api.pid)
        station = Station(base)
        mon.start()
        station.start()
        time.sleep(2)
        wanted = set(args.only.split(",")) if args.only else None
        for name, n, run in attacks(port, big, small):
            if wanted and name not in wanted:
                continue
            mon.phase = name
            t = time.perf_counter()
            answers = run()
            wall = time.perf_counter() - t
            time.sleep(0.5)  # the last samples of this phase
            mon.phase = "between"
            h = mon.health.get(name, [])
            rows.append(
                {
                    "attack": name,
                    "requests": n,
                    "answers": dict(sorted((str(k), v) for k, v in answers.items())),
                    "rss_peak_mb": round(mon.rss.get(name, float("nan")), 1),
                    "healthz_p50_ms": _pct_ms(h, 50),
                    "healthz_p99_ms": _pct_ms(h, 99),
                    "healthz_failed": mon.health_fail.get(name, 0),
                    "wall_s": round(wall, 1),
                }
            )
            print(json.dumps(rows[-1]), flush=True)
        station.stop()
        mon.stop()
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
        redis_proc.terminate()
        log.close()

    print()
    print(
        f"{'attack':<24} {'req':>4}  {'answers':<34} {'RSS MB':>7} "
        f"{'hz p50':>7} {'hz p99':>7} {'wall s':>6}"
    )
    for r in rows:
        ans = " ".join(f"{k}:{v}" for k, v in r["answers"].items())
        print(
            f"{r['attack']:<24} {r['requests']:>4}  {ans:<34} {r['rss_peak_mb']:>7} "
            f"{r['healthz_p50_ms']:>7} {r['healthz_p99_ms']:>7} {r['wall_s']:>6}"
        )
    outcomes = Counter(j["status"] for j in station.jobs)
    print(
        f"\nstation: {len(station.jobs)} jobs, {dict(outcomes)}; refused uploads "
        f"{dict(station.refused)}"
    )
    # 503 + Retry-After is load shedding (renders waiting for a slot), not a failure
    codes: Counter[str] = Counter()
    for r in rows:
        for k, v in r["answers"].items():
            codes[k] += v
    five = sum(v for k, v in codes.items() if k.isdigit() and int(k) >= 500 and k != "503")
    over = [r["attack"] for r in rows if not r["rss_peak_mb"] < RSS_LIMIT_MB]
    ok = outcomes.get("succeeded", 0) == len(station.jobs) > 0 and not over and five == 0
    print(
        f"5xx answers: {five} (besides {codes.get('503', 0)} x 503 + Retry-After: shed); "
        f"RSS over {RSS_LIMIT_MB} MB during: {over or 'none'}"
    )
    if args.json:
        args.json.write_text(
            json.dumps(
                {"attacks": rows, "station": dict(outcomes), "refused": dict(station.refused)},
                indent=1,
            )
        )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
