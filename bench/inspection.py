"""Bench of the inspection numerics (``hks.inspection``), against Open3D in the same run.

    python bench/inspection.py [--points 100000] [--repeat 3]

1. Signed distance to a triangle mesh: ``MeshSurface(V, F).signed_distance``
   against Open3D's ``RaycastingScene.compute_signed_distance`` on the same
   meshes and points (near-surface points, the inspection case): time per call
   (after a warm-up; the BVH build / scene build separately) and the largest
   disagreement.  Meshes: the asymmetric bracket polycube (synthetic.meshes)
   at three subdivisions, and a cubed sphere.
2. Deviation from a point reference: a noisy scan (noise sigma) of the filleted
   union of cubes against a dense noiseless sample of it, RMS / sigma of
   ``PointSurface.signed_distance`` (the fitted local quadric) against Open3D's
   cloud-to-cloud distance (``compute_point_cloud_distance``, the nearest
   reference point) and against the exact deviation; time of each.

Prints two tables.  Uses the machine's cores (numba threads and Open3D alike).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import open3d as o3d  # noqa: E402

from hks.inspection import MeshSurface, PointSurface  # noqa: E402
from hks.normals import oriented_normals  # noqa: E402
from synthetic import parts  # noqa: E402
from synthetic.meshes import bracket, sample_mesh  # noqa: E402


def _best(f, repeat: int) -> tuple[float, object]:  # type: ignore[no-untyped-def]
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def mesh_table(n_points: int, repeat: int) -> None:
    print(f"\n## signed distance to a mesh, {n_points} points near the surface (best of {repeat})")
    print(
        "| mesh | faces | build ours / Open3D (s) | query ours (s) | query Open3D (s) | "
        "Open3D / ours | max abs difference | sign disagreements |"
    )
    print("|---|---|---|---|---|---|---|---|")
    rng = np.random.default_rng(0)
    meshes = [(f"bracket x{k}", *bracket(k)) for k in (1, 4, 16)]
    meshes.append(("cubed sphere", *parts.rounded_box_mesh(fillet_radius=1.0, edge_length=0.01)))
    MeshSurface(*meshes[0][1:]).signed_distance(np.zeros((10, 3)))  # compile
    for name, V, F in meshes:
        on, nrm = sample_mesh(V, F, n_points, seed=1)
        diag = float(np.linalg.norm(np.ptp(V, axis=0)))
        P = on + nrm * rng.normal(0, 0.01 * diag, (n_points, 1))
        t0 = time.perf_counter()
        ours = MeshSurface(V, F)
        t_build = time.perf_counter() - t0
        t0 = time.perf_counter()
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32))
        )
        t_build_o3d = time.perf_counter() - t0
        q = o3d.core.Tensor(P.astype(np.float32))
        t_ours, d = _best(lambda: ours.signed_distance(P)[0], repeat)  # noqa: B023
        t_o3d, d3 = _best(lambda: scene.compute_signed_distance(q).numpy(), repeat)  # noqa: B023
        d, d3 = np.asarray(d), np.asarray(d3, dtype=np.float64)
        big = np.abs(d) > 1e-4 * diag  # signs of points right on the surface are moot
        print(
            f"| {name} | {F.shape[0]} | {t_build:.3f} / {t_build_o3d:.3f} | {t_ours:.4f} | "
            f"{t_o3d:.4f} | {t_o3d / t_ours:.2f} | {np.abs(np.abs(d) - np.abs(d3)).max():.2e} | "
            f"{int(np.sum(np.sign(d[big]) != np.sign(d3[big])))} |"
        )


def point_table(n_points: int, repeat: int) -> None:
    print(f"\n## deviation from a point reference, {n_points}-point scans (best of {repeat})")
    print(
        "| reference points | noise / diagonal | RMS / sigma: exact | ours (quadric) | "
        "Open3D C2C | max error ours / sigma | time ours (s) | time Open3D (s) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for n_ref in (20000, 100000):
        ref = parts.union_of_cubes(n_ref, fillet_radius=0.1, seed=1).points
        diag = float(np.linalg.norm(np.ptp(ref, axis=0)))
        surface = PointSurface(ref, oriented_normals(ref))
        pcd_ref = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ref))
        for noise in (0.001, 0.002):
            sigma = noise * diag
            scan = parts.union_of_cubes(n_points, fillet_radius=0.1, seed=2, noise=sigma)
            exact = np.einsum("ij,ij->i", scan.points - scan.surface, scan.normals)
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan.points))
            t_ours, d = _best(lambda: surface.signed_distance(scan.points), repeat)  # noqa: B023
            t_o3d, c2c = _best(
                lambda: np.asarray(pcd.compute_point_cloud_distance(pcd_ref)),  # noqa: B023
                repeat,
            )
            d = np.asarray(d)
            print(
                f"| {n_ref} | {noise:.1%} | {_rms(exact) / sigma:.3f} | {_rms(d) / sigma:.3f} | "
                f"{_rms(np.asarray(c2c)) / sigma:.3f} | {np.abs(d - exact).max() / sigma:.2f} | "
                f"{t_ours:.3f} | {t_o3d:.3f} |"
            )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    mesh_table(args.points, args.repeat)
    point_table(args.points, args.repeat)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
