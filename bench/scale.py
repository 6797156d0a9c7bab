"""Scale bench: the pipeline from 10^4 to 10^6 points, stage by stage.

    python bench/scale.py [--sizes 10000,100000,300000,1000000] [--robust-max 300000]

For each N (uniform points on the unit sphere, 100 eigenpairs, 100 scales) it
prints the time of each stage (cleaning, Laplacian, eigensolve, HKS), the
total, the peak memory above the start, and the mean / max relative error of
the 24 smallest non-zero eigenvalues; beside it, robust-laplacian +
scipy's eigsh on the same points in the same process, up to --robust-max
points (beyond that its SuperLU shift-invert takes many minutes).  The
targets of issue 8: 3*10^5 points within 3 minutes, 10^6 within 15 minutes
and 12 GB on 2 cores.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import itertools

from bench._measure import measure
from bench.spectrum import errors, run_robust
from hks import AnalysisParams, analyze_points
from synthetic import shapes


def run_pipeline(n: int) -> dict[str, float]:
    pts = shapes.sphere(n, seed=0)
    stamps: dict[str, float] = {}
    with measure() as m:
        res = analyze_points(
            pts, AnalysisParams(), progress=lambda s, f: stamps.setdefault(s, time.perf_counter())
        )
    end = time.perf_counter()
    order = ["cleaning", "laplacian", "eigensolve", "signature", "features"]
    seconds = {a: stamps[b] - stamps[a] for a, b in itertools.pairwise(order)}
    seconds["features"] = end - stamps["features"]
    mean, mx = errors(res.eigenvalues)
    return {**seconds, "total": m.seconds, "peak": m.peak_bytes, "mean": mean, "max": mx}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="10000,100000,300000,1000000")
    ap.add_argument("--robust-max", type=int, default=300000)
    args = ap.parse_args()
    run_pipeline(3000)  # compile numba kernels outside the timings
    head = (
        f"{'N':>8} {'pipeline':<9} {'clean s':>8} {'laplace s':>9} {'eigen s':>8} "
        f"{'hks s':>6} {'total s':>8} {'peak GB':>8} {'mean err':>9} {'max err':>8}"
    )
    print(head)
    print("-" * len(head))
    for n in (int(s) for s in args.sizes.split(",")):
        r = run_pipeline(n)
        print(
            f"{n:>8} {'spcl':<9} {r['cleaning']:>8.1f} {r['laplacian']:>9.1f} "
            f"{r['eigensolve']:>8.1f} {r['signature']:>6.1f} {r['total']:>8.1f} "
            f"{r['peak'] / 2**30:>8.2f} {100 * r['mean']:>8.3f}% {100 * r['max']:>7.3f}%",
            flush=True,
        )
        gc.collect()
        if n <= args.robust_max:
            b = run_robust(shapes.sphere(n, seed=0), 100)
            print(
                f"{n:>8} {'robust':<9} {'':>8} {b['build']:>9.1f} {b['eig']:>8.1f} "
                f"{b['hks']:>6.1f} {b['total']:>8.1f} {b['peak'] / 2**30:>8.2f} "
                f"{100 * b['mean']:>8.3f}% {100 * b['max']:>7.3f}%",
                flush=True,
            )
            gc.collect()


if __name__ == "__main__":
    main()
