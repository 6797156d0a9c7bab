"""Where the right part ranks among the clouds the vote shortlists, in the vote's
order and in the order ``hks.partial.identify`` registers them (the coarse check),
side by side for the same scans.

    python bench/scans.py --library 1000 --state DIR --fill-only   # once
    python bench/vote_recall.py --state DIR [--views 3] [--parts-only]

Reads the library ``bench/scans.py`` filled into ``DIR`` (its artefact store and
``bench-library.npz``; no service runs): every cloud's part-index entry as the API
reads it (``LibraryCache.part_index``: made and stored by the first run when the
library was filled before the worker stored entries).  ``--parts-only``: only the
judged parts (the 14-cloud library).  The scans: ``--views`` single views of every
judged part (as ``bench/scans.py`` takes them: 33-50 % of the surface, noise 0.2 %
of the diagonal, 2,500 points, a random pose), each analysed as the worker does
(``analyze_file``, ``analyse_shape``) and kept in ``DIR/vote-recall-<seed>/`` for
the next run.  Printed per scan: the right part's place in the vote's ``VOTED``
and after the coarse check (``hks.partial.coarse_check``), and how many scans have
it first, among the ``VERIFIED`` registered, among 8 and among the ``VOTED``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import scans as bench_scans
from hks import analyze_file
from hks.feature_sets import FeatureSet
from hks.io import write_ply
from hks.part_index import PartIndex, query_entry
from hks.partial import CHECKED, VERIFIED, VOTED, identify
from hks.shape_analysis import analyse_shape
from jobs.artifacts import decode_feature_set, encode_feature_set
from jobs.store import DirectoryStore
from service.library_cache import LibraryCache, Snapshot
from synthetic import scanner as sc
from worker.params import to_core


def _scans(state: Path, views: int, seed: int) -> list[tuple[str, Path]]:
    """Single views of every judged part, analysed once and kept under ``state``."""
    out = state / f"vote-recall-{seed}"
    out.mkdir(exist_ok=True)
    rng = np.random.default_rng(seed)
    made = []
    for part in bench_scans._parts(False, np.random.default_rng(0)):
        for j in range(views):
            path = out / f"single-{part.name}-{j}.npz"
            T = sc.random_pose(rng, scale=2.0 * part.diag)
            pts = sc.apply(T, bench_scans._query(part, "single", 2500, rng))
            if not path.exists():
                save_analysed_scan(path, pts, {"units": "mm"})
            made.append((part.name, path))
    return made


def save_analysed_scan(path: Path, points: np.ndarray, params: dict[str, object]) -> None:
    """Analyse a scan as the worker does (default parameters but ``params``) and save
    its feature set and analysed points to ``path`` (``.npz``), for the benches that
    query a filled state in-process."""
    with tempfile.NamedTemporaryFile(suffix=".ply") as f:
        write_ply(f.name, points)
        result = analyze_file(f.name, to_core(params))
    fs = analyse_shape(result, result.signature).feature_set
    assert fs is not None
    np.savez(
        path,
        features=encode_feature_set(fs),
        points=np.ascontiguousarray(result.cloud.points, dtype=np.float64),
    )


def library_index(state: Path, parts_only: bool) -> tuple[PartIndex, dict[str, str]]:
    """The part index of the library ``bench/scans.py`` filled into ``state`` (as the
    API reads it) and the judged parts' cloud ids by name; ``parts_only``: only the
    judged parts' clouds (the 14-cloud library)."""
    lib = np.load(state / "bench-library.npz")
    part_id = {str(n): str(i) for n, i in zip(lib["names"], lib["ids"], strict=True)}
    store = DirectoryStore(state / "data")
    ids = (
        sorted(part_id.values())
        if parts_only
        else sorted(p.name for p in (state / "data" / "clouds").iterdir())
    )
    view = Snapshot(
        version=1,
        ids=ids,
        index={c: i for i, c in enumerate(ids)},
        names=[None] * len(ids),
        labels={},
        descriptors=[],
        matrices={},
        tenants=["bench"] * len(ids),
    )
    cache = LibraryCache()
    t0 = time.perf_counter()
    index = cache.part_index(store, view)
    print(
        f"index of {len(index)} clouds: {time.perf_counter() - t0:.1f} s "
        f"(entries read {cache.entries_read}, made and stored {cache.entries_stored})"
    )
    return index, part_id


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--state", type=Path, required=True, help="a bench/scans.py --state DIR")
    ap.add_argument("--views", type=int, default=3, help="single views of each judged part")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--parts-only", action="store_true", help="the judged parts alone")
    args = ap.parse_args()
    index, part_id = library_index(args.state, args.parts_only)
    places: dict[str, list[int]] = {
        "vote": [],
        f"coarse check of the first {CHECKED} (the service's)": [],
        f"coarse check of the {VOTED}": [],
    }
    missing = VOTED  # the place printed for a part the vote left out

    def unregistered(key: str) -> FeatureSet:
        raise AssertionError(f"verified=0 registers nothing ({key})")

    for name, path in _scans(args.state, args.views, args.seed):
        z = np.load(path)
        fs = decode_feature_set(z["features"])
        assert fs is not None
        q = query_entry(fs, z["points"])
        right = part_id[name]
        keys = [k for k, _ in index.shortlist(q, VOTED)]
        got = [keys.index(right) if right in keys else missing]
        t1 = time.perf_counter()
        for checked in (CHECKED, VOTED):
            # identify's own order without registering (verified=0): the first
            # `checked` by the coarse check, the others after them by votes
            hits = identify(fs, index, unregistered, verified=0, checked=checked, query=q)
            order = [h.key for h in hits]
            got.append(order.index(right) if right in order else missing)
        dt = time.perf_counter() - t1
        for what, place in zip(places, got, strict=True):
            places[what].append(place)
        print(
            f"  {path.stem:<28} place in the vote {got[0] + 1:>3}, after the check of the "
            f"first {CHECKED} {got[1] + 1:>3}, of the {len(keys)} {got[2] + 1:>3} "
            f"(both checks: {dt:.2f} s)"
            + ("" if right in keys else f"  (not among the {VOTED} voted)"),
            flush=True,
        )
    n = len(places["vote"])
    print(
        f"\n| order ({n} single views, {len(index)} clouds) | 1st | in the {VERIFIED} registered "
        f"| in 8 | in the {VOTED} voted |"
    )
    print("|---|---|---|---|---|")
    for what, p in places.items():
        a = np.array(p)
        print(
            f"| {what} | {np.sum(a == 0)} | {np.sum(a < VERIFIED)} | {np.sum(a < 8)} "
            f"| {np.sum(a < missing)} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
