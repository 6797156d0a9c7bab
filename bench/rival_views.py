"""Single views of a part against a rival that shares most of its surface: is the
view told apart where it sees surface the rival lacks, and only there?

    python bench/scans.py --quick --state DIR --fill-only     # once
    python bench/rival_views.py --state DIR [--part bin --rival box] [--views 12]

Written for issue #14, ``bin.stl`` taken for ``box.stl``: the bin is the box with a
pocket cut into one face (the same outside but that face), so a view that sees only
the outer faces lies on both.  Each view is drawn as ``bench/scans.py`` draws a single
view (33-50 % of the surface, noise 0.2 % of the diagonal, 2,500 points, a random
pose), analysed as the worker does, and identified (``hks.partial.identify``) in the
judged parts' library of ``DIR`` (no service runs).  Printed per view: the share of
its points farther than 1 % of the diagonal from the rival's surface (the surface the
rival lacks: for the bin, its pocket and rim), the top hit, and the
``match_distance`` and support residual of the part and of the rival; then how often
the part is first among the views that see the rival-less surface and among those
that do not.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import scans as bench_scans
from bench.vote_recall import library_index
from hks import analyze_file
from hks.feature_sets import FeatureSet
from hks.io import write_ply
from hks.part_index import query_entry
from hks.partial import Identification, identify
from hks.shape_analysis import analyse_shape
from jobs.store import DirectoryStore
from service.library_cache import load_features
from synthetic import scanner as sc
from worker.params import to_core

#: a view "sees" the rival-less surface when more of its points than this lie on it
SEES = 0.02


def _numbers(by_name: dict[str, Identification], name: str) -> str:
    h = by_name.get(name)
    if h is None or h.registration is None:
        return f"{name} not registered"
    return f"{name} {h.distance:.3f} (support {h.registration.support_residual:.3f})"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--state", type=Path, required=True, help="a bench/scans.py --state DIR")
    ap.add_argument("--part", default="bin")
    ap.add_argument("--rival", default="box")
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()
    index, part_id = library_index(args.state, parts_only=True)
    name_of = {v: k for k, v in part_id.items()}
    store = DirectoryStore(args.state / "data")
    features: dict[str, FeatureSet] = {}

    def load(key: str) -> FeatureSet:
        if key not in features:
            features[key] = load_features(store, key)
        return features[key]

    parts = {p.name: p for p in bench_scans._parts(False, np.random.default_rng(0))}
    part, rival = parts[args.part], parts[args.rival]
    off_rival = 0.01 * part.diag
    rival_tree = cKDTree(rival.surface)
    rng = np.random.default_rng(args.seed)
    firsts: dict[bool, list[bool]] = {True: [], False: []}
    for i in range(args.views):
        canon = bench_scans._query(part, "single", 2500, rng)
        share = float(np.mean(rival_tree.query(canon)[0] > off_rival))
        pts = sc.apply(sc.random_pose(rng, scale=2.0 * part.diag), canon)
        with tempfile.NamedTemporaryFile(suffix=".ply") as f:
            write_ply(f.name, pts)
            result = analyze_file(f.name, to_core({"units": "mm"}))
        fs = analyse_shape(result, result.signature).feature_set
        assert fs is not None
        q = query_entry(fs, np.ascontiguousarray(result.cloud.points, dtype=np.float64))
        hits = identify(fs, index, load, query=q)
        by_name = {name_of[h.key]: h for h in hits}

        top = name_of[hits[0].key] if hits else "-"
        firsts[share > SEES].append(top == args.part)
        print(
            f"  view {i:>2}: {share:6.1%} off the {args.rival}, top {top:<14} "
            f"{_numbers(by_name, args.part)}, {_numbers(by_name, args.rival)}",
            flush=True,
        )
    print(
        f"\n| {args.part} single views | views | {args.part} first | {args.rival} first or other |"
    )
    print("|---|---|---|---|")
    for sees, got in firsts.items():
        what = "seeing" if sees else "not seeing"
        print(
            f"| {what} the surface the {args.rival} lacks (> {SEES:.0%} of the view) "
            f"| {len(got)} | {sum(got)} | {len(got) - sum(got)} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
