"""Partial matching of engineering parts, and the cube's corners as persistent maxima.

Run ``python -m bench.matching`` (``--quick`` for a smaller, ~2 minute run).

1. **Partial matching.**  A library of 8 complete parts, one per family of
   :mod:`synthetic.csg` (5k points, density varying 2x across the part, noise
   0.3 % of the bounding-box diagonal, random pose).  Each part is scanned again
   (a new sampling, a new pose) and cut: a limited view (``x > -0.3`` of the
   half-extent along a random direction, ~35 % removed) and random plane cuts
   removing 20, 30 and 40 % of the points.  Every scan is ranked against the
   library; the table gives the top-1 accuracy and the margin
   ``d(nearest wrong part) / d(right part) - 1`` (mean and worst; negative:
   a wrong part ranked first) for

   * ``descriptor (max)``: the directed small-time HKS distance between
     persistent maxima only -- the method before this bench existed;
   * ``descriptor``: the same with HKS minima as features too;
   * ``registration``: RANSAC over HKS feature triangles + trimmed
     point-to-plane ICP (:func:`hks.registration.register`, the default of
     :func:`hks.partial.partial_distance`).

   Three conditions: the same part, another instance of the family (every
   dimension changed by up to +-8 %), and the same part with noise 1 % of the
   bounding-box diagonal.

2. **Cube corners.**  Cube of edge 2, 10k random points, noise sigma 0.02 (1 % of
   the edge), 10 seeds: the worst distance of the 8 most persistent large-t
   maxima to their corners, for the graph maximum (the sample), the HKS peak fit
   alone and the refined position (:func:`hks.shape_analysis.maxima_of`).  The
   acceptance bound is 0.06 (3 % of the edge).
"""

from __future__ import annotations

import argparse
import itertools
import time
from collections.abc import Callable

import numpy as np

from hks import AnalysisParams, analyze_points
from hks.feature_sets import FeatureSet, features_of
from hks.partial import partial_distance
from hks.pipeline import AnalysisResult
from hks.shape_analysis import MaximaAtScale, maxima_of
from synthetic import shapes
from synthetic.csg import FAMILIES, part, sample_part
from synthetic.scans import limited_view, plane_cut

PARAMS = AnalysisParams(n_eigenpairs=60)
N_POINTS = 5000
CUTS: list[tuple[str, Callable[[np.ndarray, int], np.ndarray]]] = [
    ("view", lambda p, s: limited_view(p, seed=s)),
    ("cut20", lambda p, s: plane_cut(p, 0.2, seed=s)),
    ("cut30", lambda p, s: plane_cut(p, 0.3, seed=s)),
    ("cut40", lambda p, s: plane_cut(p, 0.4, seed=s)),
]
CORNERS = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))


def features(points: np.ndarray) -> FeatureSet:
    return features_of(analyze_points(points, PARAMS))


def library() -> dict[str, FeatureSet]:
    return {
        f: features(sample_part(part(f, 0), N_POINTS, seed=100 + i, noise=0.003, density_ratio=2.0))
        for i, f in enumerate(FAMILIES)
    }


def scans(
    instance: int, noise: float, cuts: list[tuple[str, Callable[..., np.ndarray]]]
) -> list[tuple[str, str, FeatureSet]]:
    out = []
    for i, f in enumerate(FAMILIES):
        for j, (name, cut) in enumerate(cuts):
            # sample more so that the scan keeps about N_POINTS
            full = sample_part(
                part(f, instance),
                int(N_POINTS / 0.7),
                seed=200 + 10 * i + j,
                noise=noise,
                density_ratio=2.0,
            )
            out.append((f, name, features(cut(full, 300 + j))))
    return out


def evaluate(
    dist: Callable[[FeatureSet, FeatureSet], float],
    lib: dict[str, FeatureSet],
    queries: list[tuple[str, str, FeatureSet]],
) -> tuple[float, float, float]:
    """Top-1 accuracy, mean and worst margin."""
    hits, margins = 0, []
    for fam, _, q in queries:
        d = {g: dist(q, f) for g, f in lib.items()}
        best = min(d, key=lambda g: (d[g], g))
        hits += best == fam
        other = min(v for g, v in d.items() if g != fam)
        m = other / d[fam] - 1.0 if np.isfinite(d[fam]) and d[fam] > 0 else -1.0
        margins.append(m if np.isfinite(m) else 10.0)
    return hits / len(queries), float(np.mean(margins)), float(np.min(margins))


def maxima_only(f: FeatureSet) -> FeatureSet:
    return f.subset(f.sign > 0)


METHODS: list[tuple[str, Callable[[FeatureSet, FeatureSet], float]]] = [
    (
        "descriptor (max)",
        lambda q, f: partial_distance(maxima_only(q), maxima_only(f), method="descriptor"),
    ),
    ("descriptor", lambda q, f: partial_distance(q, f, method="descriptor")),
    ("registration", lambda q, f: partial_distance(q, f, method="registration")),
]


def partial_table(quick: bool) -> None:
    cuts = CUTS[::2] if quick else CUTS
    t0 = time.perf_counter()
    lib = library()
    print(
        f"library: 8 parts, {time.perf_counter() - t0:.0f} s "
        f"(features per part: {', '.join(f'{k} {len(v)}' for k, v in lib.items())})"
    )
    conditions = [("same part", 0, 0.003), ("other instance", 1, 0.003), ("noise 1 %", 0, 0.01)]
    if quick:
        conditions = conditions[:2]
    print(
        f"\n{'condition':<16}{'method':<19}{'top-1':>7}{'mean margin':>13}{'worst':>8}{'s/pair':>8}"
    )
    for cname, inst, noise in conditions:
        t0 = time.perf_counter()
        qs = scans(inst, noise, cuts)
        t_feat = time.perf_counter() - t0
        for mname, dist in METHODS:
            t0 = time.perf_counter()
            acc, mean_m, worst = evaluate(dist, lib, qs)
            per_pair = (time.perf_counter() - t0) / (len(qs) * len(lib))
            print(f"{cname:<16}{mname:<19}{acc:>7.3f}{mean_m:>13.2f}{worst:>8.2f}{per_pair:>8.3f}")
        print(f"{'':<16}({len(qs)} scans, analysis + features {t_feat:.0f} s)")


def cube_table(seeds: range) -> None:
    print(
        f"\n{'seed':>4}{'sample':>9}{'HKS fit':>9}{'refined':>9}{'9th/8th pers.':>15}{'kinds':>8}"
    )
    worst_all = []
    for s in seeds:
        rng = np.random.default_rng(s)
        pts = shapes.cube(10_000, edge=2.0, seed=s) + rng.normal(0.0, 0.02, (10_000, 3))
        res = analyze_points(pts, PARAMS)
        row = []
        for refine, snap in ((False, True), (True, False), (True, True)):
            mx = _maxima(res, refine, snap)
            xyz = mx.position[:8] + res.cloud.offset
            d = np.linalg.norm(xyz[:, None] - CORNERS[None], axis=2)
            assert len(set(d.argmin(axis=1).tolist())) == 8
            row.append(float(d.min(axis=1).max()))
        ratio = (mx.persistence[8] / mx.persistence[7]) if len(mx) > 8 else 0.0
        kinds = "".join(k[0] for k in mx.kinds[:8])
        worst_all.append(row)
        print(f"{s:>4}{row[0]:>9.3f}{row[1]:>9.3f}{row[2]:>9.3f}{ratio:>15.4f}{kinds:>10}")
    w = np.array(worst_all)
    print(f"{'max':>4}{w[:, 0].max():>9.3f}{w[:, 1].max():>9.3f}{w[:, 2].max():>9.3f}")
    print(
        f"{'mean':>4}{w[:, 0].mean():>9.3f}{w[:, 1].mean():>9.3f}{w[:, 2].mean():>9.3f}"
        "   (bound 0.060; kinds: c = corner)"
    )


def _maxima(res: AnalysisResult, refine: bool, snap: bool) -> MaximaAtScale:
    return maxima_of(res, refine=refine, snap=snap, track=False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 cuts, 2 conditions, 5 cube seeds")
    args = ap.parse_args()
    t0 = time.perf_counter()
    print("Partial matching: 8 engineering-part families (synthetic/csg.py)")
    partial_table(args.quick)
    print(
        "\nCube of edge 2, 10k points, noise 0.02: worst corner error of the 8 most "
        "persistent large-t maxima"
    )
    cube_table(range(5) if args.quick else range(10))
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
