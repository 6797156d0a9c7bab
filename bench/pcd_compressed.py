"""binary_compressed PCD: the project's LZF decoder (``hks.io``) against Open3D's.

``python bench/pcd_compressed.py`` writes clouds of ``--sizes`` points as
binary_compressed PCD with Open3D (real LZF, back references and all), then
reads each with ``hks.io.load_points`` (what the worker calls) and with
``open3d.io.read_point_cloud`` (what it called before), best of ``--repeat``,
checks that both give the same points, and prints a table: points, file size,
seconds of each, and the ratio (ours / Open3D).  The first call of ours
includes numba's compilation unless its cache is warm; it is reported apart.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from hks.io import load_points  # noqa: E402


def _best(f: Callable[[], object], repeat: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t)
    return best, out


def main(argv: list[str] | None = None) -> int:
    import open3d as o3d

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="10000,200000,2000000")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="hks-pcd-"))
    t = time.perf_counter()
    first = tmp / "first.pcd"
    pc = o3d.geometry.PointCloud(
        o3d.utility.Vector3dVector(np.random.default_rng(0).random((100, 3)))
    )
    o3d.io.write_point_cloud(first, pc, compressed=True)
    load_points(first)
    print(f"first call of ours (numba compile or cache load): {time.perf_counter() - t:.2f} s")
    print(f"{'points':>9} {'file MB':>8} {'ours s':>8} {'open3d s':>9} {'ratio':>6}  same")
    for n in (int(x) for x in args.sizes.split(",")):
        rng = np.random.default_rng(n)
        pts = rng.normal(size=(n, 3))
        pts /= np.linalg.norm(pts, axis=1, keepdims=True)
        pts = np.round(pts * 1000) / 1000  # repetitive, as scanner grids are: LZF finds runs
        path = tmp / f"c{n}.pcd"
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        o3d.io.write_point_cloud(path, pc, compressed=True)

        def ours_read(p: Path = path) -> object:
            return load_points(p)

        def theirs_read(p: Path = path) -> object:
            return np.asarray(o3d.io.read_point_cloud(p, format="pcd").points)

        ours_s, ours = _best(ours_read, args.repeat)
        theirs_s, theirs = _best(theirs_read, args.repeat)
        same = np.array_equal(np.asarray(ours), np.asarray(theirs))
        size = path.stat().st_size / 2**20
        print(
            f"{n:>9} {size:>8.1f} {ours_s:>8.3f} {theirs_s:>9.3f} {ours_s / theirs_s:>6.2f}  {same}"
        )
        if not same:
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
