"""What storing the part-index entry in the worker costs there, and what it saves
the API's first partial query.

    python bench/part_index.py [--library 20] [--points 2500] [--sizes 2500 20000]

1. Worker side, per cloud at each of ``--sizes`` points: the analysis the worker
   runs (``analyze_points``, ``analyse_shape``), then what it now adds to it
   (``hks.part_index.model_entry`` over the stored points and
   ``IndexEntry.as_record``), and the size of the stored record.
2. API side: a library of ``--library`` generated parts (``--points`` each) in an
   artefact store, and the first ``LibraryCache.part_index`` of a fresh cache
   (what the first ``similar?mode=partial`` of an API process builds), side by
   side in this process: the entries read from the store, and made by the cache
   as before this change (the stored entries deleted).  Both indexes must hold the
   same entries, bit for bit.
3. Per partial query: the scan's query descriptors computed in the request, as
   before, and cut from the scan's stored entry (``LibraryCache.query_entry``),
   each library cloud taken as the scan; the same arrays both ways.

Run with ``nice`` on a shared machine; the load is printed with the tables.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hks import analyze_points
from hks.part_index import IndexEntry, PartIndex, model_entry, query_entry
from hks.shape_analysis import analyse_shape
from jobs.artifacts import Artifact, encode_feature_set
from jobs.store import DirectoryStore
from service.library_cache import LibraryCache, Snapshot, cloud_points, load_features
from synthetic import csg


def _cloud(i: int, n: int) -> np.ndarray:
    family = csg.FAMILIES[i % len(csg.FAMILIES)]
    return csg.sample_part(csg.part(family, i // len(csg.FAMILIES)), n, seed=i)


def _same(a: IndexEntry, b: IndexEntry) -> bool:
    return (
        a.diameter == b.diameter
        and a.sample_spacing == b.sample_spacing
        and sorted(a.descriptors) == sorted(b.descriptors)
        and all(np.array_equal(a.descriptors[k], b.descriptors[k]) for k in a.descriptors)
        and np.array_equal(a.keypoints, b.keypoints)
        and np.array_equal(a.sample, b.sample)
    )


def worker_side(sizes: list[int]) -> None:
    print(
        "| points | analysis s | + part-index entry s (median of 3) | share | record kB | radii |"
    )
    print("|---|---|---|---|---|---|")
    # the first entry pays Open3D's import (once per worker process): not timed
    fs0 = analyse_shape(analyze_points(_cloud(0, 1500))).feature_set
    assert fs0 is not None
    model_entry(fs0)
    for n in sizes:
        t0 = time.perf_counter()
        result = analyze_points(_cloud(1, n))
        sa = analyse_shape(result)
        t1 = time.perf_counter()
        assert sa.feature_set is not None, sa.unavailable
        points = np.ascontiguousarray(result.cloud.points, dtype=np.float64)
        runs = []
        for _ in range(3):  # the median of three: one run is noisy on a shared machine
            t2 = time.perf_counter()
            entry = model_entry(sa.feature_set, points)
            rec = entry.as_record()
            runs.append(time.perf_counter() - t2)
        cost = float(np.median(runs))
        print(
            f"| {result.cloud.points.shape[0]:,} | {t1 - t0:.2f} | {cost:.3f} "
            f"| {cost / (t1 - t0):.1%} | {rec.nbytes / 1e3:.0f} | {len(entry.descriptors)} |"
        )


def api_side(library: int, points: int) -> None:
    with tempfile.TemporaryDirectory(prefix="hks-bench-part-index-") as tmp:
        store = DirectoryStore(tmp)
        ids = [f"c{i:04d}" for i in range(library)]
        for i, cid in enumerate(ids):
            result = analyze_points(_cloud(i, points))
            fs = analyse_shape(result).feature_set
            assert fs is not None
            pts = np.ascontiguousarray(result.cloud.points, dtype=np.float64)
            (store.clouds / cid).mkdir()
            store.write_results(
                cid,
                {
                    Artifact.POINTS: pts,
                    Artifact.FEATURES: encode_feature_set(fs),
                    Artifact.PART_INDEX: model_entry(fs, pts).as_record(),
                },
            )

        def view() -> Snapshot:  # a new one: a snapshot keeps the index it built
            return Snapshot(
                version=1,
                ids=ids,
                index={c: i for i, c in enumerate(ids)},
                names=[None] * library,
                labels={},
                descriptors=[],
                matrices={},
                tenants=["bench"] * library,
            )

        def first_query() -> tuple[float, LibraryCache, PartIndex]:
            cache = LibraryCache()
            t0 = time.perf_counter()
            index = cache.part_index(store, view())
            return time.perf_counter() - t0, cache, index

        stored_s, stored, stored_ix = first_query()
        query_side(store, ids)
        for cid in ids:
            store.array_path(cid, Artifact.PART_INDEX).unlink()
        made_s, made, made_ix = first_query()
        again_s, again, again_ix = first_query()  # the next process, after the first stored
        same = all(
            _same(stored_ix.entry(c), made_ix.entry(c))
            and _same(made_ix.entry(c), again_ix.entry(c))
            for c in ids
        )
        print(f"\n| first partial index, {library} clouds of {points:,} points | s | entries |")
        print("|---|---|---|")
        print(f"| worker-stored entries, read | {stored_s:.3f} | read {stored.entries_read} |")
        print(
            f"| older clouds, first process: made and stored | {made_s:.2f} "
            f"| made {made.entries_made}, stored {made.entries_stored} |"
        )
        print(
            f"| older clouds, next process: read what it stored | {again_s:.3f} "
            f"| read {again.entries_read}, made {again.entries_made} |"
        )
        print(f"| ratio first / next process | {made_s / again_s:.0f}x | same entries: {same} |")
        # the write-through's own cost: one stored record rewritten (fsynced rename)
        writes = []
        for c in ids:
            rec = np.array(store.open_array(c, Artifact.PART_INDEX))
            t0 = time.perf_counter()
            store.add_to_results(c, Artifact.PART_INDEX, partial(np.asarray, rec))
            writes.append(time.perf_counter() - t0)
        print(
            f"| of which storing an entry, median (p95) | {np.median(writes):.4f} "
            f"({np.percentile(writes, 95):.4f}) a cloud | |"
        )


def query_side(store: DirectoryStore, ids: list[str]) -> None:
    """Per partial query: the scan's query descriptors computed in the request
    (before) and cut from its stored entry (after), each library cloud taken as the
    scan, median of 3; the same arrays both ways."""
    made, cut, same = [], [], True
    for cid in ids:
        fs = load_features(store, cid)
        pts = cloud_points(store, cid)
        runs_made, runs_cut = [], []
        for _ in range(3):
            t0 = time.perf_counter()
            a = query_entry(fs, pts)
            runs_made.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            b = LibraryCache().query_entry(store, cid, fs)  # a fresh cache: reads the store
            runs_cut.append(time.perf_counter() - t0)
            same = same and _same(a, b)
        made.append(float(np.median(runs_made)))
        cut.append(float(np.median(runs_cut)))
    print(f"\n| a partial query's scan descriptors, {len(ids)} scans | median s | p95 s |")
    print("|---|---|---|")
    for what, t in (
        ("computed in the request (before)", made),
        ("cut from the stored entry (after)", cut),
    ):
        print(f"| {what} | {np.median(t):.4f} | {np.percentile(t, 95):.4f} |")
    print(f"| same arrays | {same} | |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--library", type=int, default=20)
    ap.add_argument("--points", type=int, default=2500)
    ap.add_argument("--sizes", type=int, nargs="*", default=[2500, 20000])
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f}, {os.cpu_count()} cores\n")
    if args.sizes:
        worker_side(args.sizes)
    api_side(args.library, args.points)
    return 0


if __name__ == "__main__":
    sys.exit(main())
