"""Identify and pose real-looking scans against a library, as a user does, and the
Open3D baseline on the same scans in the same run.

    python bench/scans.py [--quick] [--points 4000] [--views 2]
    python bench/scans.py --library 1000 --state DIR --fill-only   # fill once
    python bench/scans.py --library 1000 --state DIR --no-baseline # query it

Starts the whole system (a private redis-server, one worker, uvicorn over real
HTTP).  The library: one instance of every generated part family
(:mod:`synthetic.csg`) plus the meshes of ``../shared/parts/*.stl`` when present
(area-uniform points on the triangles), each uploaded complete, in a random
pose, declared in ``mm``.  The queries, each from a new sampling in a new random
pose:

* ``single``: single-view scans from random directions (front-facing and
  unoccluded points: Open3D hidden point removal; density thinned by the angle of
  incidence; noise 0.2 % of the diagonal; 33-50 % of the surface kept);
* ``two-view``: two such views merged;
* ``table+1%``: a single view standing on a table plane, with 1 % uniform outliers;
* ``metres``: a single view written in metres (uploaded with ``units=m``).

``--library N`` adds distractors up to N clouds (the families with every
dimension redrawn by up to 30 %, the meshes stretched by 0.7-1.4 along each
axis: other parts, not copies), uploaded ``--distractor-points`` points each;
``--state DIR`` keeps Redis and the data, so that a later run reuses the filled
library (the fill's time is printed with it).  The first partial query, which
makes the API's index entries of every cloud, is timed apart.

Each query is uploaded (default analysis parameters, as a user would) and ranked
with ``GET /v1/clouds/{id}/similar?mode=partial``; the pose of the top hit is
compared with the truth.  The row ``service, support only`` re-ranks the same
response's registered hits by their ``support_residual`` alone (the ranking
before the visible-surface side of the distance, :mod:`hks.visibility`): before
and after on the same queries in the same run; its pose is the hit's returned
pose (refined on the full clouds for the service's top hit only).  ``in reg``:
the share of queries whose part was among the registered hits at all; ``in vote``:
among the clouds the vote shortlisted (``hks.partial.VOTED``, registered or not).  The
baseline, Open3D FPFH + RANSAC + point-to-plane ICP, registers the same query
file against every library cloud (voxel 1/40 of the diagonal; the best fitness,
then the lowest inlier RMSE, wins).

Printed per query kind and method: top-1, rotation error (median, p95, share
<= 2 degrees) and translation error (median, % of the diagonal) of the correct
hits, and p50 / p95 query time (service: the ``similar`` request, and the CPU
the API process spent on it, all its threads, which a shared machine's load
changes much less than the wall time; upload to ``succeeded`` is printed
separately).  ``--dump FILE`` writes every query's results: two runs of the
same seed on copies of the same state give the same bytes when the code's
answers are the same.  The baseline's time grows linearly with
the library: its time at 1,000 clouds is extrapolated from this library's size.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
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
from synthetic import csg  # noqa: E402
from synthetic import scanner as sc  # noqa: E402

#: ../shared/parts beside the checkout (a worktree one level deeper finds it too)
PARTS_DIRS = (REPO.parent / "shared" / "parts", REPO.parents[1] / "shared" / "parts")
KINDS = ("single", "two-view", "table+1%", "metres")
DENSE = 40_000  # surface points the views are taken from


@dataclass
class Part:
    name: str
    surface: np.ndarray  # (DENSE, 3) canonical frame
    diag: float


@dataclass
class Outcome:
    kind: str
    part: str
    hit: str | None = None
    rot_deg: float = math.nan
    trans_pct: float = math.nan
    query_s: float = math.nan
    #: CPU seconds the API process spent while the query ran (all its threads; the
    #: machine is shared, so wall time alone says little about the code)
    query_cpu_s: float = math.nan
    upload_s: float = math.nan
    failed: str | None = None
    #: the pose puts the scan on the part as well as the truth does (ADD-S within
    #: 0.25 % of the diagonal of the true pose's): right, up to the part's symmetry
    pose_ok: bool = False
    #: the right part was among the registered (posed) hits / among the voted ones
    registered: bool = False
    voted: bool = False


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux ``/proc``; nan elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return math.nan
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _stl_surface(path: Path, n: int, rng: np.random.Generator) -> np.ndarray:
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(path))  # type: ignore[arg-type]
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.triangles, dtype=np.int64)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = rng.choice(F.shape[0], size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return a[tri] + u[:, None] * (b[tri] - a[tri]) + v[:, None] * (c[tri] - a[tri])


#: ``--unseen``: exact CAD models of six more families (:mod:`synthetic.cad_meshes`,
#: made for issue 12's accuracy bench after identification was tuned: no constant of
#: the query path was chosen on them).  Not the ``csg`` families of the same names:
#: other shapes (a straight pipe, a bent channel, a flange with a hub, ...).
UNSEEN = ("pipe", "slotted_plate", "channel", "stepped_shaft", "flange", "gear")


def _parts(quick: bool, rng: np.random.Generator, unseen: bool = False) -> list[Part]:
    out = []
    for fam in csg.FAMILIES:
        s = csg.sample_part(csg.part(fam, 0), DENSE, seed=1, pose=False)
        out.append(Part(fam, s, sc.diagonal(s)))
    found = [d for d in PARTS_DIRS if d.is_dir()]
    if found:
        for p in sorted(found[0].glob("*.stl")):
            s = _stl_surface(p, DENSE, rng)
            out.append(Part(p.stem, s, sc.diagonal(s)))
    if unseen:
        from synthetic import cad_meshes

        for k, fam in enumerate(UNSEEN):
            s, _ = cad_meshes.sample_on_mesh(getattr(cad_meshes, fam)(), DENSE, seed=100 + k)
            out.append(Part(f"cad-{fam}", s, sc.diagonal(s)))
    return out


def _distractors(n: int, rng: np.random.Generator) -> list[Part]:
    """``n`` other parts for a large library: the generated families with every
    dimension redrawn (``jitter`` 0.3, instances 1, 2, ...) and the meshes of
    ``../shared/parts`` stretched by 0.7-1.4 along each axis: parts a shop could
    own, none a copy of a judged one."""
    meshes = []
    found = [d for d in PARTS_DIRS if d.is_dir()]
    if found:
        meshes = [_stl_surface(p, DENSE // 4, rng) for p in sorted(found[0].glob("*.stl"))]
    out = []
    for k in range(n):
        if meshes and k % 4 == 3:
            s = meshes[(k // 4) % len(meshes)] * rng.uniform(0.7, 1.4, 3)
            name = f"d{k}-mesh"
        else:
            fam = csg.FAMILIES[k % len(csg.FAMILIES)]
            s = csg.sample_part(csg.part(fam, k + 1, jitter=0.3), DENSE // 4, seed=k, pose=False)
            name = f"d{k}-{fam}"
        out.append(Part(name, s, sc.diagonal(s)))
    return out


def _upload_many(
    client: httpx.Client, clouds: list[tuple[str, np.ndarray]], window: int = 48
) -> list[str]:
    """Upload every cloud, at most ``window`` jobs outstanding; their cloud ids in order."""
    ids: list[str] = []
    jobs: list[tuple[str, str]] = []
    done = 0
    for k, (name, pts) in enumerate(clouds):
        while len(jobs) - done >= window:
            done = _reap(client, jobs, done)
            time.sleep(0.2)
        r = client.post(
            "/v1/clouds",
            files={"file": (f"{name}.ply", _ply(pts))},
            data={"params": json.dumps({"units": "mm"}), "name": name},
        )
        r.raise_for_status()
        jobs.append((name, r.headers["location"]))
        ids.append(r.json()["cloud_id"])
        if (k + 1) % 100 == 0:
            print(f"  uploaded {k + 1} / {len(clouds)}", flush=True)
    while done < len(jobs):
        done = _reap(client, jobs, done)
        time.sleep(0.5)
    return ids


def _reap(client: httpx.Client, jobs: list[tuple[str, str]], done: int) -> int:
    """Advance past the finished jobs at the head of ``jobs``; a failed one raises."""
    while done < len(jobs):
        name, url = jobs[done]
        job = client.get(url).json()
        if job["status"] not in ("succeeded", "failed", "canceled"):
            break
        if job["status"] != "succeeded":
            raise RuntimeError(f"{name}: {job.get('error')}")
        done += 1
    return done


def _subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return points[rng.permutation(points.shape[0])[:n]] if points.shape[0] > n else points


def _view(part: Part, rng: np.random.Generator) -> np.ndarray:
    """A single view keeping 33-50 % of the surface (redrawn until it does)."""
    for _ in range(20):
        d = sc.random_direction(rng)
        idx = sc.visible(part.surface, d)
        if 0.33 <= idx.size / part.surface.shape[0] <= 0.5 or _ == 19:
            return sc.single_view(part.surface, d, rng, noise=0.002)
    raise AssertionError


def _query(part: Part, kind: str, n: int, rng: np.random.Generator) -> np.ndarray:
    if kind == "two-view":
        v = np.vstack([_view(part, rng), _view(part, rng)])
        return _subsample(v, int(1.5 * n), rng)
    v = _subsample(_view(part, rng), n, rng)
    if kind == "table+1%":
        up = sc.random_direction(rng)
        v = sc.add_outliers(sc.add_table(v, up, rng), 0.01, rng)
    return v


def _ply(points: np.ndarray) -> bytes:
    buf = io.BytesIO()
    write_ply(buf, points)
    return buf.getvalue()


def _upload(
    client: httpx.Client, points: np.ndarray, name: str, params: dict[str, object]
) -> tuple[str, float]:
    t0 = time.perf_counter()
    r = client.post(
        "/v1/clouds",
        files={"file": (f"{name}.ply", _ply(points))},
        data={"params": json.dumps(params), "name": name},
    )
    r.raise_for_status()
    job_url, cloud_id = r.headers["location"], r.json()["cloud_id"]
    while (job := client.get(job_url).json())["status"] not in ("succeeded", "failed", "canceled"):
        time.sleep(0.05)
    if job["status"] != "succeeded":
        raise RuntimeError(f"{name}: {job.get('error')}")
    return cloud_id, time.perf_counter() - t0


def _adds(T: np.ndarray, scan: np.ndarray, library: np.ndarray, diag: float) -> float:
    """Mean distance of the scan under ``T`` to the library cloud, % of the diagonal."""
    from scipy.spatial import cKDTree

    return float(cKDTree(library).query(sc.apply(T, scan))[0].mean()) / diag * 100.0


def _pose_error(
    T: np.ndarray, T_true: np.ndarray, centre: np.ndarray, diag: float
) -> tuple[float, float]:
    dR = T[:3, :3] @ T_true[:3, :3].T
    rot = math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(dR)) - 1.0) / 2.0))))
    c = np.append(centre, 1.0)
    trans = float(np.linalg.norm((T @ c)[:3] - (T_true @ c)[:3])) / diag * 100.0
    return rot, trans


def _o3d_cloud(points: np.ndarray, voxel: float) -> tuple[Any, Any]:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    down = pc.voxel_down_sample(voxel)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(  # type: ignore[call-arg]
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
    )
    return down, fpfh


def _baseline(
    query: np.ndarray, library: list[tuple[str, np.ndarray]], voxel: float
) -> tuple[str, np.ndarray, float]:
    """Open3D FPFH + RANSAC + point-to-plane ICP against every library cloud."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    src, src_f = _o3d_cloud(query, voxel)
    best: tuple[float, float, str, np.ndarray] | None = None
    for name, pts in library:
        dst, dst_f = _o3d_cloud(pts, voxel)
        ransac = reg.registration_ransac_based_on_feature_matching(
            src,
            dst,
            src_f,
            dst_f,
            True,
            1.5 * voxel,
            reg.TransformationEstimationPointToPoint(False),
            3,
            [
                reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel),
            ],
            reg.RANSACConvergenceCriteria(100000, 0.999),
        )
        icp = reg.registration_icp(
            src, dst, 0.8 * voxel, ransac.transformation, reg.TransformationEstimationPointToPlane()
        )
        key = (icp.fitness, -icp.inlier_rmse)
        if best is None or key > best[:2]:
            best = (icp.fitness, -icp.inlier_rmse, name, np.asarray(icp.transformation))
    assert best is not None
    return best[2], best[3], time.perf_counter() - t0


def _table(outcomes: dict[str, list[Outcome]], library_size: int) -> str:
    lines = [
        f"{'kind':<10} {'method':<22} {'n':>3} {'top-1':>6} {'in reg':>6} {'in vote':>7} "
        f"{'fail':>4} "
        f"{'rot p50':>7} {'rot p95':>7} {'<=2deg':>6} {'pose ok':>7} {'tr% p50':>7} "
        f"{'q p50 s':>7} {'q p95 s':>7} {'cpu p50':>7} {'cpu p95':>7} {'@1000 p95 s':>11}"
    ]
    lines.append("-" * len(lines[0]))
    for kind in KINDS:
        for method, rows in outcomes.items():
            rs = [o for o in rows if o.kind == kind]
            if not rs:
                continue
            ok = [o for o in rs if o.hit == o.part]
            rot = np.array([o.rot_deg for o in ok]) if ok else np.array([np.nan])
            tr = np.array([o.trans_pct for o in ok]) if ok else np.array([np.nan])
            q = np.array([o.query_s for o in rs if math.isfinite(o.query_s)] or [np.nan])
            p95 = float(np.percentile(q, 95))
            cpu = np.array([o.query_cpu_s for o in rs if math.isfinite(o.query_cpu_s)] or [np.nan])
            at1000 = p95 * 1000 / library_size if method.startswith("open3d") else math.nan
            lines.append(
                f"{kind:<10} {method:<22} {len(rs):>3} {len(ok) / len(rs):>6.2f} "
                + (
                    f"{np.mean([o.registered for o in rs]):>6.2f} "
                    f"{np.mean([o.voted for o in rs]):>7.2f} "
                    if method.startswith("service")
                    else f"{'':>6} {'':>7} "
                )
                + f"{sum(o.failed is not None for o in rs):>4} "
                f"{np.median(rot):>7.2f} {np.percentile(rot, 95):>7.2f} "
                f"{np.mean(rot <= 2.0):>6.2f} "
                f"{(np.mean([o.pose_ok for o in ok]) if ok else math.nan):>7.2f} "
                f"{np.median(tr):>7.2f} "
                f"{np.median(q):>7.3f} {p95:>7.3f} "
                f"{np.median(cpu):>7.3f} {np.percentile(cpu, 95):>7.3f} "
                + (f"{at1000:>11.1f}" if math.isfinite(at1000) else f"{'':>11}")
            )
    return "\n".join(lines)


def main() -> int:
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one query of each kind per part")
    ap.add_argument("--points", type=int, default=4000, help="points of a single view")
    ap.add_argument("--views", type=int, default=2, help="single-view queries per part")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--parts", type=int, default=0, help="only the first N parts (0: all)")
    ap.add_argument(
        "--unseen",
        action="store_true",
        help="also the six exact CAD families of synthetic.cad_meshes (UNSEEN), after the "
        "others: parts no constant of the query path was tuned on",
    )
    ap.add_argument(
        "--query-every",
        type=int,
        default=1,
        help="queries for every k-th part only (all in the library)",
    )
    ap.add_argument(
        "--library",
        type=int,
        default=0,
        help="fill the library up to N clouds with distractors (other parts; 0: none)",
    )
    ap.add_argument(
        "--distractor-points", type=int, default=1500, help="points of a distractor upload"
    )
    ap.add_argument(
        "--state",
        type=Path,
        help="keep Redis and the data here; a later run with the same directory reuses "
        "the library it holds (fill once, query many times)",
    )
    ap.add_argument("--workers", type=int, default=1, help="analysis worker processes")
    ap.add_argument("--fill-only", action="store_true", help="fill the library and stop")
    ap.add_argument(
        "--dump",
        type=Path,
        help="write every query's partial results (JSON lines, without the query's own "
        "id): two runs of the same seed and state compare bit for bit",
    )
    ap.add_argument(
        "--show-hits",
        action="store_true",
        help="print each query's registered hits: name distance / support_residual / unseen",
    )
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    parts = _parts(args.quick, rng, args.unseen)
    if args.parts:
        parts = parts[: args.parts]
    n_single = 1 if args.quick else args.views

    tmp = args.state or Path(tempfile.mkdtemp(prefix="hks-bench-scans-"))
    tmp.mkdir(parents=True, exist_ok=True)
    saved = tmp / "bench-library.npz"
    redis_proc, url = redis_server.start(tmp / "redis")
    port = redis_server.free_port()
    env = {**os.environ, "REDIS_URL": url, "DATA_DIR": str(tmp / "data"), "WORKERS": "1"}
    env["MAX_UPLOAD_BYTES"] = str(64 * 2**20)
    logs = [open(tmp / "worker.log", "wb"), open(tmp / "http.log", "wb")]  # noqa: SIM115
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "worker.main", "--workers", str(args.workers)],
            cwd=REPO,
            env=env,
            stdout=logs[0],
            stderr=subprocess.STDOUT,
        ),
        subprocess.Popen(
            api_command("127.0.0.1", port),
            cwd=REPO,
            env=env,
            stdout=logs[1],
            stderr=subprocess.STDOUT,
        ),
    ]
    base = f"http://127.0.0.1:{port}"
    dump = open(args.dump, "w") if args.dump else None  # noqa: SIM115
    n_lib, fill_s = len(parts), math.nan
    outcomes: dict[str, list[Outcome]] = {
        "service (partial)": [],
        "service, support only": [],
        "open3d fpfh+ransac+icp": [],
    }
    try:
        wait_ready(base, procs[1])
        with httpx.Client(base_url=base, timeout=600) as client:
            lib_pts: list[tuple[str, np.ndarray]] = []
            lib_pose: dict[str, np.ndarray] = {}
            lib_ids: dict[str, str] = {}
            if saved.exists():  # a library this state directory holds already
                z = np.load(saved)
                for k, name in enumerate(z["names"].tolist()):
                    lib_pts.append((name, z[f"pts{k}"]))
                    lib_pose[name], lib_ids[str(z["ids"][k])] = z[f"pose{k}"], name
                fill_s, n_lib = float(z["fill_s"]), int(z["library_size"])
                rng = np.random.default_rng([args.seed, 1])  # queries differ from the fill's
            else:
                for part in parts:
                    T = sc.random_pose(rng, scale=2.0 * part.diag)
                    pts = sc.apply(T, _subsample(part.surface, args.points * 2, rng))
                    cid, _ = _upload(client, pts, part.name, {"units": "mm"})
                    lib_pts.append((part.name, pts))
                    lib_pose[part.name], lib_ids[cid] = T, part.name
                extra = _distractors(max(args.library - len(parts), 0), rng)
                t0 = time.perf_counter()
                clouds = [
                    (
                        d.name,
                        sc.apply(
                            sc.random_pose(rng, scale=2.0 * d.diag),
                            _subsample(d.surface, args.distractor_points, rng),
                        ),
                    )
                    for d in extra
                ]
                _upload_many(client, clouds)
                fill_s, n_lib = time.perf_counter() - t0, len(parts) + len(extra)
                ids = {n: c for c, n in lib_ids.items()}
                np.savez(
                    saved,
                    names=np.array([n for n, _ in lib_pts]),
                    ids=np.array([ids[n] for n, _ in lib_pts]),
                    fill_s=fill_s,
                    library_size=n_lib,
                    **{f"pts{k}": p for k, (_, p) in enumerate(lib_pts)},
                    **{f"pose{k}": lib_pose[n] for k, (n, _) in enumerate(lib_pts)},
                )
            lib_map = dict(lib_pts)
            print(
                f"library: {n_lib} clouds ({', '.join(p.name for p in parts)}"
                + (
                    f" and {n_lib - len(parts)} distractors, filled in {fill_s:.0f} s"
                    if n_lib > len(parts)
                    else ""
                )
                + ")",
                flush=True,
            )
            if args.fill_only:
                return 0
            # the API builds its index entries on the first partial query (every
            # cloud's descriptors, once): timed apart from the queries
            t0 = time.perf_counter()
            client.get(
                f"/v1/clouds/{next(iter(lib_ids))}/similar", params={"mode": "partial", "limit": 3}
            ).raise_for_status()
            warm_s = time.perf_counter() - t0
            print(f"first partial query (index entries of {n_lib} clouds): {warm_s:.1f} s")
            for part in parts[:: max(1, args.query_every)]:
                kinds = ["single"] * n_single + ["two-view", "table+1%", "metres"]
                for kind in kinds:
                    Tq = sc.random_pose(rng, scale=2.0 * part.diag)
                    canon = _query(part, kind, args.points, rng)
                    pts_mm = sc.apply(Tq, canon)
                    params: dict[str, object] = {"units": "m" if kind == "metres" else "mm"}
                    if kind == "table+1%":  # the user knows the part stood on a table
                        params["remove_support_plane"] = True
                    upload_pts = pts_mm / 1000.0 if kind == "metres" else pts_mm
                    T_true = lib_pose[part.name] @ np.linalg.inv(Tq)
                    centre = pts_mm.mean(axis=0)
                    truth_adds = _adds(T_true, pts_mm, lib_map[part.name], part.diag)
                    o = Outcome(kind, part.name)
                    before = Outcome(kind, part.name)
                    try:
                        cid, o.upload_s = _upload(client, upload_pts, f"q-{part.name}", params)
                        t0, c0 = time.perf_counter(), _cpu_seconds(procs[1].pid)
                        r = client.get(
                            f"/v1/clouds/{cid}/similar", params={"mode": "partial", "limit": 24}
                        )
                        o.query_s = time.perf_counter() - t0
                        o.query_cpu_s = _cpu_seconds(procs[1].pid) - c0
                        before.query_s, before.upload_s = o.query_s, o.upload_s
                        before.query_cpu_s = o.query_cpu_s
                        r.raise_for_status()
                        hits = r.json()["results"]  # the distractors compete too
                        if dump is not None:
                            dump.write(json.dumps({"kind": kind, "part": part.name, "hits": hits}))
                            dump.write("\n")
                        posed = [h for h in hits if h["pose"] is not None]
                        o.registered = before.registered = any(
                            lib_ids.get(h["cloud_id"], h["name"]) == part.name for h in posed
                        )
                        o.voted = before.voted = any(
                            lib_ids.get(h["cloud_id"], h["name"]) == part.name for h in hits
                        )
                        by_support = sorted(
                            posed,
                            key=lambda h: (
                                h["support_residual"]
                                if h["support_residual"] is not None
                                else math.inf
                            ),
                        )
                        for out, top in ((o, hits[:1]), (before, by_support[:1])):
                            if not top:
                                continue
                            out.hit = lib_ids.get(top[0]["cloud_id"], top[0]["name"])
                            if out.hit == part.name and top[0]["pose"] is not None:
                                T_est = np.asarray(top[0]["pose"])
                                out.rot_deg, out.trans_pct = _pose_error(
                                    T_est, T_true, centre, part.diag
                                )
                                out.pose_ok = (
                                    out.rot_deg <= 2.0
                                    or _adds(T_est, pts_mm, lib_map[part.name], part.diag)
                                    <= truth_adds + 0.25
                                )
                        if args.show_hits:
                            print(
                                "    hits: "
                                + ", ".join(
                                    f"{lib_ids.get(h['cloud_id'], h['name'])} {h['distance']:.3f}"
                                    f" / {h['support_residual']:.3f} / {h['unseen']:.3f}"
                                    for h in posed
                                    if h["support_residual"] is not None and h["unseen"] is not None
                                ),
                                flush=True,
                            )
                        client.delete(f"/v1/clouds/{cid}")  # queries do not join the library
                    except (RuntimeError, httpx.HTTPError) as e:
                        o.failed = before.failed = str(e)
                    outcomes["service (partial)"].append(o)
                    outcomes["service, support only"].append(before)
                    if not args.no_baseline:
                        b = Outcome(kind, part.name)
                        name, T, b.query_s = _baseline(pts_mm, lib_pts, part.diag / 40.0)
                        b.hit = name
                        if name == part.name:
                            b.rot_deg, b.trans_pct = _pose_error(T, T_true, centre, part.diag)
                            b.pose_ok = (
                                b.rot_deg <= 2.0
                                or _adds(T, pts_mm, lib_map[part.name], part.diag)
                                <= truth_adds + 0.25
                            )
                        outcomes["open3d fpfh+ransac+icp"].append(b)
                    print(
                        f"  {kind:<9} {part.name:<14} service -> {o.hit} "
                        f"(support only -> {before.hit}) "
                        f"({o.rot_deg:.2f} deg, {o.query_s:.2f} s, cpu {o.query_cpu_s:.2f} s, "
                        f"upload {o.upload_s:.1f} s)"
                        + (f" FAILED {o.failed}" if o.failed else "")
                        + (
                            ""
                            if args.no_baseline
                            else f"; open3d -> {b.hit} ({b.rot_deg:.2f} deg, {b.query_s:.1f} s)"
                        ),
                        flush=True,
                    )
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(60)
        redis_proc.terminate()
        redis_proc.wait(10)
        if dump is not None:
            dump.close()
    up = np.array([o.upload_s for o in outcomes["service (partial)"] if math.isfinite(o.upload_s)])
    print()
    print(
        f"bench/scans.py: {n_lib} library clouds"
        + (f" (filled in {fill_s:.0f} s)" if math.isfinite(fill_s) else "")
        + f", {os.cpu_count()} cores, seed {args.seed}; "
        f"service upload->succeeded p50 {np.median(up):.1f} s, p95 {np.percentile(up, 95):.1f} s"
    )
    print(_table(outcomes, n_lib))
    print(
        "rot/tr: errors of the correct hits' poses against the truth; pose ok: rot <= 2 deg, or "
        "the scan lies on the part as well as under the true pose (ADD-S within 0.25 % of the "
        "diagonal: the same pose up to the part's symmetry).  @1000: the baseline's p95 scaled "
        "linearly to a 1,000-cloud library (it registers against every cloud)."
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
