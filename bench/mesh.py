"""Mesh bench: a CAD-style mesh analysed on its triangles, against scans of the same part.

    python bench/mesh.py [--targets 5000,20000,80000] [--scan 20000] [--k 40]

Parts are exact meshes triangulated the way CAD exports are (few, long, thin
triangles): a box 1 x 0.6 x 0.4 (12 triangles) and a closed cylinder r = 0.3,
h = 1 (64 sides: long strips and cap fans).  For each refinement target
(``AnalysisParams.mesh_vertices``) it prints the vertices after refinement, the
time of ``hks.analyze_mesh`` and the mean / max relative error of the 30
smallest non-zero eigenvalues against the reference: the same mesh refined to
four times the largest target (the refinement's own convergence).  Then a
uniform random scan of the part (``--scan`` points) through ``hks.analyze_points``
and through robust-laplacian + eigsh on the same points, against the same
reference: how far a scan's spectrum is from its CAD model's.  Each part's rows
are computed in one run.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np
import scipy.sparse.linalg as sla

from hks import AnalysisParams, TriangleMesh, analyze_mesh, analyze_points


def box() -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[x, y, z] for x in (0, 1.0) for y in (0, 0.6) for z in (0, 0.4)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return v, np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])


def cylinder(r: float = 0.3, h: float = 1.0, sides: int = 64) -> tuple[np.ndarray, np.ndarray]:
    a = 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
    v = np.vstack(
        [np.c_[ring, np.zeros(sides)], np.c_[ring, np.full(sides, h)], [[0, 0, 0]], [[0, 0, h]]]
    )
    f = []
    for i in range(sides):
        j = (i + 1) % sides
        f += [(i, j, sides + j), (i, sides + j, sides + i)]  # side strips
        f += [(2 * sides, j, i), (2 * sides + 1, sides + i, sides + j)]  # cap fans
    return v, np.array(f)


def sample(v: np.ndarray, f: np.ndarray, n: int, seed: int) -> np.ndarray:
    """Area-uniform random points on the triangles."""
    rng = np.random.default_rng(seed)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    t = rng.choice(f.shape[0], n, p=area / area.sum())
    u, w = rng.random(n), rng.random(n)
    flip = u + w > 1
    u[flip], w[flip] = 1 - u[flip], 1 - w[flip]
    return a[t] + u[:, None] * (b[t] - a[t]) + w[:, None] * (c[t] - a[t])


def errors(vals: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    a, b = np.sort(vals)[1:31], np.sort(ref)[1:31]
    rel = np.abs(a - b) / b
    return float(rel.mean()), float(rel.max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", default="5000,20000,80000")
    ap.add_argument("--scan", type=int, default=20000)
    ap.add_argument("--k", type=int, default=40)
    args = ap.parse_args()
    targets = [int(s) for s in args.targets.split(",")]
    # warm the compiled kernels once (numba compiles at a process's first call)
    analyze_mesh(TriangleMesh(*box()), AnalysisParams(n_eigenpairs=10, mesh_vertices=500))
    head = f"{'part':<9} {'input':<22} {'vertices':>9} {'time s':>7} {'mean err':>9} {'max err':>8}"
    print(head)
    print("-" * len(head))
    for name, (v, f) in (("box", box()), ("cylinder", cylinder())):
        p = AnalysisParams(n_eigenpairs=args.k)
        ref = analyze_mesh(
            TriangleMesh(v, f), AnalysisParams(n_eigenpairs=args.k, mesh_vertices=4 * max(targets))
        )
        rows = []
        for target in targets:
            t0 = time.perf_counter()
            r = analyze_mesh(
                TriangleMesh(v, f), AnalysisParams(n_eigenpairs=args.k, mesh_vertices=target)
            )
            rows.append(
                (
                    f"mesh, target {target}",
                    r.cloud.points.shape[0],
                    time.perf_counter() - t0,
                    errors(r.eigenvalues, ref.eigenvalues),
                )
            )
        pts = sample(v, f, args.scan, seed=1)
        t0 = time.perf_counter()
        s = analyze_points(pts, p)
        rows.append(
            (
                f"scan {args.scan}, spcl",
                args.scan,
                time.perf_counter() - t0,
                errors(s.eigenvalues, ref.eigenvalues),
            )
        )
        try:
            import robust_laplacian

            t0 = time.perf_counter()
            L, M = robust_laplacian.point_cloud_laplacian(pts)
            vals = sla.eigsh(L, k=args.k, M=M, sigma=-1e-8)[0]
            rows.append(
                (
                    f"scan {args.scan}, robust",
                    args.scan,
                    time.perf_counter() - t0,
                    errors(vals, ref.eigenvalues),
                )
            )
        except ImportError:  # pragma: no cover - the dev extra has it
            pass
        for label, n, secs, (mean, mx) in rows:
            print(
                f"{name:<9} {label:<22} {n:>9} {secs:>7.1f} {100 * mean:>8.2f}% {100 * mx:>7.2f}%",
                flush=True,
            )
        print(
            f"{name:<9} reference: mesh of {ref.cloud.points.shape[0]} vertices, "
            f"area {ref.diagnostics['area']:.4f} (exact {_area(v, f):.4f})"
        )


def _area(v: np.ndarray, f: np.ndarray) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


if __name__ == "__main__":
    main()
