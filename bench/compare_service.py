"""Bench of ``GET /v1/clouds/{scan}/compare/{ref}`` over real HTTP, against the same
core calls in this process.

    python bench/compare_service.py [--sizes 20000,100000] [--eigenpairs 60]

Starts the whole system (a private redis-server, one worker, uvicorn, as
``make run`` does).  For each N: a reference (the filleted union of cubes, N
noiseless points) and a scan of it (N points, noise 0.2 % of the diagonal, a
random pose) are uploaded and analysed; then

* ``core s``: what the request computes, called here on the stored arrays:
  ``register`` of the two stored feature sets, ``refine_pose``, the reference
  surface (``PointSurface``, KD-tree) and ``signed_distance`` of every scan
  point, ``summarize``;
* ``first compare s``: the first request for the pair (the same work, plus
  reading the artefacts and answering);
* ``cached compare ms``: p50 of 20 requests at other tolerances (the pair's
  deviations are cached; regions are recomputed per tolerance);
* ``render.png?compare ms``: the deviation map, from the cache.

Also prints RMS / sigma of each comparison.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import httpx  # noqa: E402
import numpy as np  # noqa: E402

from bench._system import running_system  # noqa: E402
from hks.inspection import PointSurface, refine_pose, summarize  # noqa: E402
from hks.io import write_ply  # noqa: E402
from hks.registration import register  # noqa: E402
from jobs.artifacts import Artifact, decode_feature_set  # noqa: E402
from jobs.store import DirectoryStore  # noqa: E402
from synthetic import parts, scans  # noqa: E402


def _upload(client: httpx.Client, path: Path, params: str) -> str:
    with open(path, "rb") as f:
        r = client.post("/v1/clouds", files={"file": (path.name, f)}, data={"params": params})
    r.raise_for_status()
    job_url, cloud_id = r.headers["location"], r.json()["cloud_id"]
    while (job := client.get(job_url).json())["status"] not in ("succeeded", "failed"):
        time.sleep(0.1)
    if job["status"] != "succeeded":
        raise RuntimeError(f"job {job}")
    return str(cloud_id)


def _core(store: DirectoryStore, scan: str, ref: str, spacing: float, tol: float) -> float:
    t0 = time.perf_counter()
    fs = decode_feature_set(store.open_array(scan, Artifact.FEATURES))
    fr = decode_feature_set(store.open_array(ref, Artifact.FEATURES))
    assert fs is not None and fr is not None
    reg = register(fs, fr)
    S = np.asarray(store.open_array(scan, Artifact.POINTS))
    P = np.asarray(store.open_array(ref, Artifact.POINTS))
    N = np.asarray(store.open_array(ref, Artifact.NORMALS), dtype=np.float64)
    surface = PointSurface(P, N)
    R, t, _ = refine_pose(
        S, P, N, reg.rotation, reg.translation, gate=3 * spacing, tree=surface.tree
    )
    posed = S @ R.T + t
    d = surface.signed_distance(posed)
    summarize(
        posed,
        d,
        tol,
        np.asarray(store.open_array(scan, Artifact.NEIGHBORS)),
        areas=np.asarray(store.open_array(scan, Artifact.MASS)),
    )
    return time.perf_counter() - t0


def main() -> int:
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="20000,100000")
    ap.add_argument("--eigenpairs", type=int, default=60)
    args = ap.parse_args()
    params = f'{{"n_eigenpairs": {args.eigenpairs}, "n_scales": 24}}'
    tmp = Path(tempfile.mkdtemp(prefix="hks-bench-"))
    store = DirectoryStore(tmp / "data")
    rows = []
    with running_system(tmp) as base, httpx.Client(base_url=base, timeout=900) as client:
        for n in [int(s) for s in args.sizes.split(",")]:
            ref = parts.union_of_cubes(n, fillet_radius=0.15, seed=1).points
            diag = float(np.linalg.norm(np.ptp(ref, axis=0)))
            sigma = 0.002 * diag
            scan = parts.union_of_cubes(n, fillet_radius=0.15, seed=2, noise=sigma).points
            scan = scan @ scans.random_rotation(5).T + [30.0, -7.0, 2.0]
            write_ply(tmp / "ref.ply", ref)
            write_ply(tmp / "scan.ply", scan)
            rid = _upload(client, tmp / "ref.ply", params)
            sid = _upload(client, tmp / "scan.ply", params)
            spacing = float(client.get(f"/v1/clouds/{rid}").json()["spacing"])
            core_s = _core(store, sid, rid, spacing, 0.005 * diag)
            t0 = time.perf_counter()
            r = client.get(f"/v1/clouds/{sid}/compare/{rid}")
            first_s = time.perf_counter() - t0
            r.raise_for_status()
            rms = r.json()["rms"] / sigma
            cached = []
            for k in range(20):
                t1 = time.perf_counter()
                client.get(
                    f"/v1/clouds/{sid}/compare/{rid}",
                    params={"tolerance": (0.002 + 0.0005 * k) * diag},
                ).raise_for_status()
                cached.append((time.perf_counter() - t1) * 1e3)
            t1 = time.perf_counter()
            client.get(f"/v1/clouds/{sid}/render.png", params={"compare": rid}).raise_for_status()
            render_ms = (time.perf_counter() - t1) * 1e3
            rows.append((n, core_s, first_s, float(np.median(cached)), render_ms, rms))
    print(f"compare bench: {os.cpu_count()} cores, {args.eigenpairs} eigenpairs")
    print(
        "| points (scan = reference) | core s | first compare s | first / core | "
        "cached compare ms (p50) | render.png?compare ms | RMS / sigma |"
    )
    print("|---|---|---|---|---|---|---|")
    for n, core_s, first_s, cached_ms, render_ms, rms in rows:
        print(
            f"| {n} | {core_s:.2f} | {first_s:.2f} | {first_s / core_s:.2f} | "
            f"{cached_ms:.1f} | {render_ms:.0f} | {rms:.3f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
