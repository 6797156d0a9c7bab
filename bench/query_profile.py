"""Where a partial query's CPU goes at a large library: ``hks.partial.identify`` on
scans of every kind of ``bench/scans.py``, per stage, and the answers to compare
two versions of the code bit for bit.

    python bench/scans.py --library 1000 --state DIR --fill-only   # once
    python bench/query_profile.py --state DIR [--per-kind 3] [--dump FILE] [--profile N]

Reads the library ``bench/scans.py`` filled into ``DIR`` as the API does
(``bench/vote_recall.py``'s :func:`library_index`: ``LibraryCache.part_index``
over the store; the registered models' feature sets through the same cache).
The scans: ``--per-kind`` of each kind of ``bench/scans.py`` (single view,
two views merged, table plane and 1 % outliers, metres), of judged parts in
turn, each analysed as the worker does (``analyze_file`` with the upload's
params, ``analyse_shape``) and kept in ``DIR/query-profile-<seed>/`` for the next
run.  Each query runs as the similar route runs it (its query entry from its
own model entry, :func:`hks.part_index.query_entry_of`), once, in order, the
caches warming as in a service; the first is a warm-up (not counted).

Printed: CPU (``time.process_time``, all threads) and wall per query, p50 / p95
per kind, and with ``--profile`` the cumulative time of the stages (the vote,
coarse checks, registration, search around the pose, visibility) over all
queries.  ``--dump FILE``: every query's hits (key, votes, coarse score,
distance, pose and residuals as exact hex floats): the same bytes for the same
answers.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import scans as bench_scans
from bench.vote_recall import library_index, save_analysed_scan
from hks import partial
from hks.feature_sets import FeatureSet
from hks.part_index import model_entry, query_entry_of
from hks.partial import Identification, identify
from jobs.artifacts import decode_feature_set
from jobs.store import DirectoryStore
from service.library_cache import LibraryCache
from synthetic import scanner as sc

#: functions whose cumulative time is printed (``--profile``): the stages of a query
STAGES = (
    ("vote (PartIndex.votes)", "part_index.py", "votes"),
    ("coarse checks", "partial.py", "coarse_check"),
    ("  coarse poses", "part_index.py", "coarse_poses"),
    ("  visible surface", "visibility.py", "visible_surface"),
    ("register", "registration.py", "register"),
    ("search around", "registration.py", "search_around"),
    ("  ICP (_icp_batch)", "registration.py", "_icp_batch"),
    ("  model surfaces", "registration.py", "_model_surface"),
    ("feature sets read", "library_cache.py", "load_features"),
    ("model visibility", "partial.py", "model_visibility"),
    ("width (scan)", "part_index.py", "width"),
)


def _scans(state: Path, per_kind: int, seed: int) -> list[tuple[str, Path]]:
    """``per_kind`` scans of each kind, analysed once and kept under ``state``."""
    out = state / f"query-profile-{seed}"
    out.mkdir(exist_ok=True)
    rng = np.random.default_rng(seed)
    parts = bench_scans._parts(False, np.random.default_rng(0))
    made = []
    k = 0
    for kind in bench_scans.KINDS:
        for j in range(per_kind):
            part = parts[(3 * k + 1) % len(parts)]
            k += 1
            path = out / f"{kind}-{part.name}-{j}.npz"
            T = sc.random_pose(rng, scale=2.0 * part.diag)
            pts = sc.apply(T, bench_scans._query(part, kind, 2500, rng))
            params: dict[str, object] = {"units": "m" if kind == "metres" else "mm"}
            if kind == "table+1%":
                params["remove_support_plane"] = True
            if not path.exists():
                save_analysed_scan(path, pts / 1000.0 if kind == "metres" else pts, params)
            made.append((kind, path))
    return made


def _hex(a: np.ndarray | float) -> list[str] | str:
    if isinstance(a, float):
        return a.hex()
    return [float(x).hex() for x in np.asarray(a, dtype=np.float64).ravel()]


def _answer(hits: list[Identification]) -> list[dict[str, object]]:
    out: list[dict[str, object]] = []
    for h in hits:
        row: dict[str, object] = {
            "key": h.key,
            "votes": _hex(float(h.votes)),
            "coarse": _hex(float(h.coarse_score)),
            "distance": _hex(float(h.distance)),
        }
        r = h.registration
        if r is not None:
            row |= {
                "R": _hex(r.rotation),
                "t": _hex(r.translation),
                "res": _hex(float(r.residual)),
                "sup": _hex(float(r.support_residual)),
                "ov": _hex(float(r.overlap)),
                "inl": r.inliers,
                "corr": [r.correspondences.a_index.tolist(), r.correspondences.b_index.tolist()],
            }
        if h.visibility is not None:
            row["unseen"] = _hex(float(h.visibility.unseen))
        out.append(row)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--state", type=Path, required=True, help="a bench/scans.py --state DIR")
    ap.add_argument("--per-kind", type=int, default=3, help="scans of each kind")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--dump", type=Path, help="write every query's hits (exact floats)")
    ap.add_argument("--profile", type=int, default=0, help="print the N costliest functions too")
    args = ap.parse_args()
    index, _ = library_index(args.state, False)
    store = DirectoryStore(args.state / "data")
    cache = LibraryCache()

    def features(key: str) -> FeatureSet:
        return cache.features(store, key)

    scans = _scans(args.state, args.per_kind, args.seed)
    if args.profile:  # cProfile sees one thread: the registrations in it (same answers)
        partial.VERIFY_THREADS = 1
    prof = cProfile.Profile(time.process_time)  # CPU: the machine may be shared
    rows: dict[str, list[tuple[float, float]]] = {}
    dump = open(args.dump, "w") if args.dump else None  # noqa: SIM115
    for n, (kind, path) in enumerate(scans):
        z = np.load(path)
        fs = decode_feature_set(z["features"])
        assert fs is not None
        own = model_entry(fs, z["points"])  # what the worker stores for the scan
        q = query_entry_of(own)
        assert q is not None
        if n == 0:  # warm-up: imports, the first feature sets
            identify(fs, index, features, query=query_entry_of(model_entry(fs, z["points"])))
        c0, t0 = time.process_time(), time.perf_counter()
        if args.profile:
            prof.enable()
        hits = identify(fs, index, features, query=q)
        if args.profile:
            prof.disable()
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        rows.setdefault(kind, []).append((cpu, wall))
        print(f"  {path.stem:<28} cpu {cpu:5.2f} s  wall {wall:5.2f} s  top {hits[0].key}")
        if dump is not None:
            dump.write(json.dumps({"scan": path.stem, "hits": _answer(hits)}) + "\n")
    if dump is not None:
        dump.close()
    print(f"\n| kind ({len(index)} clouds) | n | cpu p50 s | cpu p95 s | wall p50 s | wall p95 s |")
    print("|---|---|---|---|---|---|")
    every = [r for rs in rows.values() for r in rs]
    for kind, rs in [*rows.items(), ("all", every)]:
        a = np.array(rs)
        print(
            f"| {kind} | {a.shape[0]} | {np.median(a[:, 0]):.3f} | {np.percentile(a[:, 0], 95):.3f}"
            f" | {np.median(a[:, 1]):.3f} | {np.percentile(a[:, 1], 95):.3f} |"
        )
    if args.profile:
        st = pstats.Stats(prof)
        total = sum(r[0] for r in every)
        print(f"\n| stage ({len(every)} queries, cumulative s) | s | s a query |")
        print("|---|---|---|")
        for label, file, fn in STAGES:
            cum = sum(
                v[3]
                for (f, _, func), v in st.stats.items()  # type: ignore[attr-defined]
                if f.endswith(file) and func == fn
            )
            print(f"| {label} | {cum:.2f} | {cum / len(every):.3f} |")
        print(f"| (CPU of the queries, all threads) | {total:.2f} | {total / len(every):.3f} |")
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(args.profile)
        print(buf.getvalue())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
