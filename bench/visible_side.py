"""The two sides of the partial ranking on the queries of ``bench/scans.py``: top-1
by the two-sided distance, recorded and recomputed with this checkout's
:mod:`hks.visibility`, and by the support residual alone, in one process.

    python bench/scans.py --quick --points 2500 --unseen --state DIR --fill-only  # once
    python bench/visible_side.py --state DIR --collect FILE.npz   # identify, record
    python bench/visible_side.py --collect FILE.npz               # re-rank only

Written for issue #14 (the right part's visible surface 9-17 % "unexplained" on
the ``--unseen`` parts).  ``--state`` regenerates ``bench/scans.py --quick``'s
queries of that state (the same seed: the same clouds), analyses each as the
worker does and identifies it (:func:`hks.partial.identify`, no service) in the
state's library; every registered hit's pose and support residual, the scan's
sample and the models' samples are written to ``--collect``.  Without
``--state`` the recorded hits are re-ranked: each hit's visibility is computed
again under its recorded pose with this checkout's
:func:`hks.partial.model_visibility`, so a change of the visible side is
measured on the same poses in seconds (the registration, which does not depend
on it, is not run again).  Printed: top-1 per kind for the recorded two-sided
distance, the recomputed one, and the support residual alone; then each query
whose top-1 differs between them, with every hit's distance / support / unseen.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import scans as bench_scans
from hks.feature_sets import FeatureSet
from hks.partial import model_visibility
from hks.registration import Registration
from hks.visibility import two_sided_distance

KINDS = ("single", "two-view", "table+1%", "metres")


def collect(state: Path, out: Path, points: int, seed: int) -> None:
    from bench.vote_recall import library_index
    from hks import analyze_file
    from hks.io import write_ply
    from hks.part_index import query_entry
    from hks.partial import identify
    from hks.shape_analysis import analyse_shape
    from jobs.store import DirectoryStore
    from service.library_cache import load_features
    from synthetic import scanner as sc
    from worker.params import to_core

    index, part_id = library_index(state, parts_only=True)
    name_of = {v: k for k, v in part_id.items()}
    store = DirectoryStore(state / "data")
    features: dict[str, FeatureSet] = {}

    def load(key: str) -> FeatureSet:
        if key not in features:
            features[key] = load_features(store, key)
        return features[key]

    parts = bench_scans._parts(True, np.random.default_rng(seed), True)
    rng = np.random.default_rng([seed, 1])  # as bench/scans.py on a filled state
    rec: dict[str, Any] = {}  # arrays (Any: np.savez's keywords are typed as its flags)
    q = 0
    for part in parts:
        for kind in KINDS:
            Tq = sc.random_pose(rng, scale=2.0 * part.diag)
            canon = bench_scans._query(part, kind, points, rng)
            pts = sc.apply(Tq, canon)
            params: dict[str, object] = {"units": "m" if kind == "metres" else "mm"}
            if kind == "table+1%":
                params["remove_support_plane"] = True
            with tempfile.NamedTemporaryFile(suffix=".ply") as f:
                write_ply(f.name, pts / 1000.0 if kind == "metres" else pts)
                result = analyze_file(f.name, to_core(params))
            fs = analyse_shape(result, result.signature).feature_set
            assert fs is not None
            entry = query_entry(fs, np.ascontiguousarray(result.cloud.points, dtype=np.float64))
            hits = [h for h in identify(fs, index, load, query=entry) if h.registration]
            rec[f"q{q}_meta"] = np.array([kind, part.name])
            rec[f"q{q}_sample"] = fs.sample
            rec[f"q{q}_spacing"] = np.array(fs.sample_spacing)
            rec[f"q{q}_keys"] = np.array([name_of[h.key] for h in hits])
            for j, h in enumerate(hits):
                r = h.registration
                assert r is not None
                rec[f"q{q}_h{j}"] = np.concatenate(
                    [r.rotation.ravel(), r.translation, [r.support_residual, h.distance]]
                )
            print(
                f"{q:>3} {kind:<9} {part.name:<18} top {name_of[hits[0].key] if hits else '-'}",
                flush=True,
            )
            q += 1
    for key in sorted({k for k in part_id}):
        fs = load(part_id[key])
        rec[f"m_{key}_sample"] = fs.sample
        rec[f"m_{key}_spacing"] = np.array(fs.sample_spacing)
    rec["queries"] = np.array(q)
    np.savez_compressed(out, **rec)


def _features(sample: np.ndarray, spacing: float) -> FeatureSet:
    """A FeatureSet carrying only what :func:`model_visibility` reads (its sample
    and sample spacing: the recorded arrays, not a new analysis)."""
    fs = FeatureSet.__new__(FeatureSet)
    object.__setattr__(fs, "sample", sample)
    object.__setattr__(fs, "sample_spacing", float(spacing))
    return fs


def rerank(path: Path, show: bool) -> None:
    z = np.load(path)
    models: dict[str, FeatureSet] = {}
    for k in z.files:
        if k.startswith("m_") and k.endswith("_sample"):
            name = k[2 : -len("_sample")]
            models[name] = _features(z[k], float(z[f"m_{name}_spacing"]))
    tops: dict[str, dict[str, list[bool]]] = {
        m: {kind: [] for kind in KINDS} for m in ("recorded", "now", "support only")
    }
    lines = []
    for q in range(int(z["queries"])):
        kind, part = (str(s) for s in z[f"q{q}_meta"])
        scan = _features(z[f"q{q}_sample"], float(z[f"q{q}_spacing"]))
        rows = []
        for j, key in enumerate(str(s) for s in z[f"q{q}_keys"]):
            h = z[f"q{q}_h{j}"]
            reg = Registration.__new__(Registration)
            object.__setattr__(reg, "rotation", h[:9].reshape(3, 3))
            object.__setattr__(reg, "translation", h[9:12])
            object.__setattr__(reg, "support_residual", float(h[12]))
            vis = model_visibility(scan, models[key], reg)
            now = two_sided_distance(float(h[12]), vis)
            rows.append((key, float(h[13]), now, float(h[12]), vis.unseen if vis else 1.0))
        got = {}
        for m, col in (("recorded", 1), ("now", 2), ("support only", 3)):
            top = min(rows, key=lambda r: (r[col], r[0]))[0] if rows else "-"
            got[m] = top
            tops[m][kind].append(top == part)
        if show and (len(set(got.values())) > 1 or got["now"] != part):
            lines.append(
                f"  {kind:<9} {part:<18} recorded {got['recorded']}, now {got['now']}, "
                f"support {got['support only']}: "
                + ", ".join(
                    f"{r[0]} {r[1]:.3f}->{r[2]:.3f} / {r[3]:.3f} / {r[4]:.3f}" for r in rows
                )
            )
    print(f"\n{path}: top-1 of {int(z['queries'])} queries\n")
    print("| kind | two-sided, recorded | two-sided, this checkout | support residual only |")
    print("|---|---|---|---|")
    for kind in KINDS:
        cells = [np.mean(tops[m][kind]) if tops[m][kind] else float("nan") for m in tops]
        print(f"| {kind} | " + " | ".join(f"{c:.2f}" for c in cells) + " |")
    if lines:
        print(
            "\nqueries whose top-1 differs or is wrong (distance recorded->now / support / unseen):"
        )
        print("\n".join(lines))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--state", type=Path, help="a filled bench/scans.py --unseen state")
    ap.add_argument("--collect", type=Path, required=True, help="the recorded hits (.npz)")
    ap.add_argument("--points", type=int, default=2500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quiet", action="store_true", help="the table only")
    args = ap.parse_args()
    if args.state is not None:
        collect(args.state, args.collect, args.points, args.seed)
    rerank(args.collect, not args.quiet)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
