"""Spectrum bench: the README's core API beside robust-laplacian + eigsh, same points, same run.

    python bench/spectrum.py [--sizes 5000,20000,100000,300000] [--k 100]
                             [--threads 1] [--repeats 3]

The "spcl" rows time exactly the calls the README shows (``op =
point_cloud_laplacian(points)``, ``laplacian_spectrum(op, ...)``, ``default_times``,
``heat_kernel_signature``: the path ``hks.analyze_points`` takes); the "robust" rows
time robust-laplacian's ``point_cloud_laplacian`` and ``scipy.sparse.linalg.eigsh``
(shift-invert, SuperLU).  Both are warmed once on a small cloud first (numba
compiles our kernels at the first call of a process, ~10 s, cached on disk after
that), so the rows are steady-state.

Threads, the same for both sides: ``--threads T`` (default 1) caps every BLAS and
OpenMP pool (threadpoolctl) and numba's threads at T for the whole row.
``laplacian_spectrum`` runs its BLAS single-threaded whatever T (hks.determinism:
the same bits on every machine); robust-laplacian's ARPACK and SuperLU get T.  With
T = 1 both sides use one core, so the ratio compares work, not how many cores each
grabs on a machine shared with other jobs (with the default two OpenBLAS threads
and another job running, robust's eigsh was measured up to 6x slower than with one).

For each N (uniform points on the unit sphere) it prints the Laplacian build
time, the eigensolve time for k eigenpairs, the HKS time (100 default scales), the
wall and CPU time of the whole, the peak memory above the start of each pipeline,
and the mean / max relative error of the 24 smallest non-zero eigenvalues against
l(l+1), for both pipelines, and the ratio of their wall times.  The two run
interleaved in one process; for N <= 50 000 each runs ``--repeats`` times
(alternating) and the row is its fastest repetition, since the noise of a shared
machine only ever adds time.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numba
import numpy as np
import scipy.sparse.linalg as sla
from threadpoolctl import threadpool_limits

from bench._measure import measure
from hks import (
    default_times,
    heat_kernel_signature,
    laplacian_spectrum,
    point_cloud_laplacian,
)
from hks.spectrum import Spectrum, SpectrumDiagnostics
from synthetic import shapes
from synthetic.shapes import SPHERE_EIGENVALUES

FIRST_24 = SPHERE_EIGENVALUES[1:25]


def errors(vals: np.ndarray) -> tuple[float, float]:
    v = np.sort(vals)
    nz = v[v > 1e-6 * v[-1]][:24]
    rel = np.abs(nz - FIRST_24[: nz.size]) / FIRST_24[: nz.size]
    return float(rel.mean()), float(rel.max())


def run_spcl(pts: np.ndarray, k: int) -> dict[str, float]:
    out: dict[str, float] = {}
    with measure() as total:
        with measure() as m_build:
            op = point_cloud_laplacian(pts)
        with measure() as m_eig:
            spec = laplacian_spectrum(op, n_eigenpairs=k, seed=0)
        with measure() as m_hks:
            heat_kernel_signature(spec, default_times(spec, 100))
    out.update(
        build=m_build.seconds,
        eig=m_eig.seconds,
        hks=m_hks.seconds,
        total=total.seconds,
        cpu=total.cpu_seconds,
        peak=total.peak_bytes,
        area=op.total_area / (4 * np.pi),
    )
    out["mean"], out["max"] = errors(spec.eigenvalues)
    return out


def run_robust(pts: np.ndarray, k: int) -> dict[str, float]:
    import robust_laplacian

    out: dict[str, float] = {}
    with measure() as total:
        with measure() as m_build:
            L, M = robust_laplacian.point_cloud_laplacian(pts)
        with measure() as m_eig:
            vals, vecs = sla.eigsh(L, k=k, M=M, sigma=-1e-8)
        with measure() as m_hks:
            m = M.diagonal()
            spec = Spectrum(
                np.sort(vals),
                vecs,
                m,
                SpectrumDiagnostics(0.0, 1, float(m.sum()), "eigsh", 0.0, 0.0),
            )
            pos = np.sort(vals)
            t = np.geomspace(4 * np.log(10) / pos[-1], 4 * np.log(10) / pos[1], 100)
            heat_kernel_signature(spec, t)
    out.update(
        build=m_build.seconds,
        eig=m_eig.seconds,
        hks=m_hks.seconds,
        total=total.seconds,
        cpu=total.cpu_seconds,
        peak=total.peak_bytes,
        area=float(M.sum()) / (4 * np.pi),
    )
    out["mean"], out["max"] = errors(vals)
    return out


def fastest(runs: list[dict[str, float]]) -> dict[str, float]:
    return min(runs, key=lambda r: r["total"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="5000,20000,100000,300000")
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1, help="BLAS/OpenMP/numba threads, both sides")
    ap.add_argument("--repeats", type=int, default=3, help="runs of each pipeline for N <= 50k")
    ap.add_argument("--no-robust", action="store_true", help="skip the baseline")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    with threadpool_limits(limits=args.threads):
        table(sizes, args)


def table(sizes: list[int], args: argparse.Namespace) -> None:
    # warm both once (numba's compiled kernels, imports) so that the first row is
    # not a compile time
    run_spcl(shapes.sphere(2000, seed=99), 20)
    if not args.no_robust:
        run_robust(shapes.sphere(2000, seed=99), 20)
    print(
        f"threads: {args.threads} (BLAS, OpenMP and numba, both pipelines; hks's "
        "eigensolve BLAS always 1)"
    )
    head = (
        f"{'N':>7} {'pipeline':<8} {'build s':>8} {'eig s':>7} {'hks s':>6} {'total s':>8} "
        f"{'cpu s':>6} {'peak MB':>8} {'area':>6} {'mean err':>9} {'max err':>8} "
        f"{'time ratio':>10}"
    )
    print(head)
    print("-" * len(head))
    for n in sizes:
        pts = shapes.sphere(n, seed=0)
        repeats = args.repeats if n <= 50_000 else 1
        runs: dict[str, list[dict[str, float]]] = {"spcl": [], "robust": []}
        for _ in range(max(repeats, 1)):
            runs["spcl"].append(run_spcl(pts, args.k))
            gc.collect()
            if not args.no_robust:
                runs["robust"].append(run_robust(pts, args.k))
                gc.collect()
        rows = {name: fastest(r) for name, r in runs.items() if r}
        for name, r in rows.items():
            ratio = (
                f"{r['total'] / rows['robust']['total']:.2f}x"
                if name == "spcl" and "robust" in rows
                else ""
            )
            print(
                f"{n:>7} {name:<8} {r['build']:>8.1f} {r['eig']:>7.1f} {r['hks']:>6.2f} "
                f"{r['total']:>8.1f} {r['cpu']:>6.1f} {r['peak'] / 2**20:>8.0f} "
                f"{r['area']:>6.3f} {100 * r['mean']:>8.2f}% {100 * r['max']:>7.2f}% "
                f"{ratio:>10}",
                flush=True,
            )


if __name__ == "__main__":
    main()
