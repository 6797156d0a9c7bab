"""Accuracy bench: spectra of CAD parts against a converged mesh FEM, same points, same run.

    python bench/accuracy.py [--sizes 20000,100000] [--quick] [--parts washer,tray]

For every part (generated CAD-like families with exact meshes from
``synthetic.cad_meshes``, plus the meshes in ``../shared/parts/*.stl`` when
that folder exists), scaled to unit area, and every N: N area-uniform random
points on the mesh triangles in a random pose, then

* ``pipeline``: ``hks.analyze_points(points)`` with default parameters, as a
  user calls it (100 eigenpairs, HKS included in the time);
* ``robust``: ``robust_laplacian.point_cloud_laplacian`` + shift-invert eigsh
  (same number of eigenpairs) on the same points;

each against the reference: the 30 smallest non-zero eigenvalues of
``robust_laplacian.mesh_laplacian`` (intrinsic Delaunay cotan, lumped mass) on
the part's own mesh refined twice (edges <= h and <= h / 2, flat faces kept
exactly).  The columns ``ref d mean/max`` are the two levels' relative
difference: the reference has converged to about that (the finer level's own
error is about a third of it for an O(h^2) method).  ``wall/eps`` is the
thinnest wall (``synthetic.cad_meshes.wall_thickness``) in sample spacings
``sqrt(1/N)``; the issue's targets apply where it is at least 2: mean error
<= 4 % at 20k and <= 2 % at 100k, area within 1 %, and never worse than robust.
"""

from __future__ import annotations

import argparse
import gc
import glob
import hashlib
import math
import os
import sys
import time
from collections.abc import Callable

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np
import scipy.sparse.linalg as sla

import hks
from synthetic import cad_meshes as cm
from synthetic.scans import random_rotation
from synthetic.shapes import sphere

# ../shared/parts of the checkout (a worktree passes --shared-dir)
SHARED_PARTS = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "parts")
N_EIG = 30


def generated_parts() -> dict[str, Callable[[], cm.Mesh]]:
    """The generated families; thin walls given in spacings at 20k or 100k points."""

    def thin(build: Callable[[float], cm.Mesh], spacings: float, n: int) -> Callable[[], cm.Mesh]:
        return lambda: build(cm.wall_for_spacings(build, spacings, n))

    return {
        "plate 3 eps@20k": thin(cm.plate_with_holes, 3.0, 20_000),
        "plate 2 eps@20k": thin(cm.plate_with_holes, 2.0, 20_000),
        "plate 2 eps@100k": thin(cm.plate_with_holes, 2.0, 100_000),
        "washer 2 eps@20k": thin(cm.washer, 2.0, 20_000),
        "washer 2 eps@100k": thin(cm.washer, 2.0, 100_000),
        "block holes+pocket": cm.block_with_holes_and_pocket,
        "ribbed plate": cm.ribbed_plate,
        "fillet r=0.02": lambda: cm.filleted_box(0.02),
        "fillet r=0.08": lambda: cm.filleted_box(0.08),
        "fillet r=0.18": lambda: cm.filleted_box(0.18),
        "tray 3 eps@20k": thin(cm.tray, 3.0, 20_000),
        "hollow box 3 eps@20k": thin(cm.hollow_box, 3.0, 20_000),
        "sheet bracket": cm.sheet_bracket,
        # not tuned on (docs/accuracy.md, "Parts not tuned on"): judged as they came
        "new pipe 5 eps@20k": thin(cm.pipe, 5.0, 20_000),
        "new slot plate 4.5 eps@20k": thin(cm.slotted_plate, 4.5, 20_000),
        "new channel 4 eps@20k": thin(cm.channel, 4.0, 20_000),
        "new stepped shaft": cm.stepped_shaft,
        "new flange": cm.flange,
        "new gear": cm.gear,
    }


def shared_parts(folder: str = SHARED_PARTS) -> dict[str, Callable[[], cm.Mesh]]:
    out: dict[str, Callable[[], cm.Mesh]] = {}
    for path in sorted(glob.glob(os.path.join(folder, "*.stl"))):
        out[os.path.basename(path)] = lambda p=path: cm.read_binary_stl(p)  # type: ignore[misc]
    return out


def reference(mesh: cm.Mesh, h: float, cache: str) -> tuple[np.ndarray, float, float]:
    """Eigenvalues of the finer level and the two levels' mean / max relative difference.

    Cached under ``cache`` by a hash of the mesh and ``h`` (the FEM is the slow part).
    """
    key = hashlib.sha1(mesh.vertices.tobytes() + mesh.faces.tobytes() + repr(h).encode())
    path = os.path.join(cache, f"ref-{key.hexdigest()[:16]}.npz")
    if cache and os.path.exists(path):
        z = np.load(path)
        coarse, fine = z["coarse"], z["fine"]
    else:
        coarse = cm.fem_eigenvalues(cm.refine_to_length(mesh, h), N_EIG)
        fine = cm.fem_eigenvalues(cm.refine_to_length(mesh, h / 2), N_EIG)
        if cache:
            os.makedirs(cache, exist_ok=True)
            np.savez(path, coarse=coarse, fine=fine)
    d = np.abs(coarse - fine) / fine
    return fine, float(d.mean()), float(d.max())


def errors(vals: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    v = np.sort(np.asarray(vals))
    nz = v[v > 1e-6 * v[-1]][: ref.size]
    rel = np.abs(nz - ref[: nz.size]) / ref[: nz.size]
    return float(rel.mean()), float(rel.max())


def run_pipeline(pts: np.ndarray) -> tuple[np.ndarray, float, float, dict[str, object]]:
    t0 = time.perf_counter()
    res = hks.analyze_points(pts)
    return (
        res.eigenvalues,
        float(res.diagnostics["area"]),
        time.perf_counter() - t0,
        res.diagnostics,
    )


def run_robust(pts: np.ndarray, k: int) -> tuple[np.ndarray, float, float]:
    import robust_laplacian

    t0 = time.perf_counter()
    L, M = robust_laplacian.point_cloud_laplacian(pts)
    vals = sla.eigsh(L, k=k, M=M, sigma=-1e-8, which="LM")[0]
    return np.sort(vals), float(M.sum()), time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="20000,100000")
    ap.add_argument("--quick", action="store_true", help="20k points, a few parts")
    ap.add_argument("--parts", default="", help="comma-separated name prefixes")
    ap.add_argument("--no-robust", action="store_true")
    ap.add_argument("--no-shared", action="store_true", help="skip ../shared/parts")
    ap.add_argument("--shared-dir", default=SHARED_PARTS, help="folder of the shared STL parts")
    ap.add_argument("--robust-k", type=int, default=100, help="eigenpairs of the baseline")
    ap.add_argument("--ref-h", type=float, default=0.01, help="coarse reference edge length")
    ap.add_argument("--cache", default="var/accuracy-cache", help="reference cache ('' = none)")
    args = ap.parse_args()
    sizes = [20_000] if args.quick else [int(s) for s in args.sizes.split(",")]
    parts = generated_parts()
    if not args.no_shared:
        parts.update(shared_parts(args.shared_dir))
    if args.quick and not args.parts:
        keep = ("plate 3", "washer 2 eps@20k", "block", "fillet r=0.08", "tray", "sheet")
        parts = {k: v for k, v in parts.items() if k.startswith(keep) or k.endswith(".stl")}
    if args.parts:
        pre = tuple(p.strip() for p in args.parts.split(","))
        parts = {k: v for k, v in parts.items() if k.startswith(pre)}
    hks.analyze_points(sphere(3000, seed=9))  # compile numba kernels first
    head = (
        f"{'part':<26} {'N':>6} {'wall/eps':>8} {'ref d mean/max':>15} "
        f"{'pipeline mean/max':>18} {'area':>6} {'s':>6} "
        f"{'robust mean/max':>16} {'area':>6} {'s':>6}  verdict"
    )
    print(head)
    print("-" * len(head), flush=True)
    for name, build in parts.items():
        mesh, _ = cm.scaled_to_unit_area(build())
        ref, dmean, dmax = reference(mesh, args.ref_h, args.cache)
        wall = cm.wall_thickness(mesh)
        for i, n in enumerate(sizes):
            eps = 1.0 / math.sqrt(n)
            pts, _ = cm.sample_on_mesh(mesh, n, seed=1000 + i)
            pts = pts @ random_rotation(seed=7 + i).T
            vals, area, secs, diag = run_pipeline(pts)
            pm, px = errors(vals, ref)
            gc.collect()
            if args.no_robust:
                rm = rx = ra = rs = float("nan")
            else:
                rv, ra, rs = run_robust(pts, args.robust_k)
                rm, rx = errors(rv, ref)
                gc.collect()
            walls = wall / eps
            target = 0.04 if n <= 20_000 else 0.02
            if walls < 2:
                verdict = "below 2 eps"
            else:
                ok = pm <= target and abs(area - 1) <= 0.01 and not (pm > rm)
                verdict = "meets" if ok else "MISSES"
            print(
                f"{name:<26} {n:>6} {walls:>8.1f} {100 * dmean:>6.2f}%/{100 * dmax:>5.2f}% "
                f"{100 * pm:>8.2f}%/{100 * px:>7.2f}% {area:>6.3f} {secs:>6.1f} "
                f"{100 * rm:>7.2f}%/{100 * rx:>6.2f}% {ra:>6.3f} {rs:>6.1f}  {verdict}",
                flush=True,
            )
            walls_found = diag.get("walls")
            if isinstance(walls_found, dict) and walls_found.get("warning"):
                print(f"{'':<26} diagnostics: {walls_found['warning']}", flush=True)


if __name__ == "__main__":
    main()
