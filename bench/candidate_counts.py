"""How many voted clouds ``hks.partial.identify`` should check coarsely and register:
every policy replayed on the same registrations.

    python bench/scans.py --library 1000 --state DIR --fill-only   # once
    python bench/candidate_counts.py --state DIR [--set bench|views]

Written for issue #14 (at 1,000 clouds a part voted below a dozen variants of its
family was never registered).  The scans: ``--set bench``, the 28 queries of
``bench/scans.py --quick --points 2500 --query-every 2`` on a filled state (the same
scans as that run's: its random draws replayed; a single view, two views, a table
scan with 1 % outliers and a metre scan of every other judged part, analysed
in-process as the worker does, with the bench's parameters); ``--set views``, the 42
single views of ``bench/vote_recall.py``.  Each analysed scan is kept under ``DIR``.

For each scan, every voted cloud (``hks.partial.VOTED``) is checked coarsely
(:func:`hks.partial.coarse_check`), and registered and scored as identify does
(``register`` from the coarse poses, ``search_around``, ``match_distance``) when any
policy below may register it: the first 8 by votes, the first 8 by the check, and the
right part when voted.  A cloud's registration and distance do not depend on which
others are registered, so each policy (checked, registered) is replayed on those
numbers: identify's order (the first ``checked`` by the check, the rest by votes),
the first ``registered`` of it ranked by distance.  Printed: per policy, the scans
whose part comes first and whose part is registered; the misses; then per miss where
it was lost.  The registrations are kept in ``DIR/candidate-counts-<set>.pkl``: a
second run replays without registering.
"""

from __future__ import annotations

import argparse
import pickle
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import scans as bench_scans
from bench import vote_recall
from hks.part_index import query_entry
from hks.partial import VOTED, coarse_check, match_distance
from hks.registration import register, search_around
from jobs.artifacts import decode_feature_set
from jobs.store import DirectoryStore
from service.library_cache import load_features
from synthetic import scanner as sc

#: (checked, registered) replayed; (12, 4) were identify's counts before issue 14
POLICIES = [(12, 4), (16, 4), (24, 4), (24, 5), (24, 6), (24, 8)]
#: clouds registered per scan besides the right part: the first this many by votes
#: and by the coarse check (every policy above registers among them)
REGISTERED = 8


def _bench_scans(state: Path) -> list[tuple[str, Path]]:
    """The 28 queries of ``bench/scans.py --quick --points 2500 --query-every 2`` on a
    filled state (seed 0), analysed as the worker analyses the uploads."""
    out = state / "candidate-counts-bench"
    out.mkdir(exist_ok=True)
    rng = np.random.default_rng(0)
    parts = bench_scans._parts(True, rng)
    rng = np.random.default_rng([0, 1])  # as bench/scans.py on a filled state
    made = []
    for part in parts[::2]:
        for kind in ["single", "two-view", "table+1%", "metres"]:
            Tq = sc.random_pose(rng, scale=2.0 * part.diag)
            canon = bench_scans._query(part, kind, 2500, rng)
            path = out / f"{part.name}-{kind}.npz"
            if not path.exists():
                params: dict[str, object] = {"units": "m" if kind == "metres" else "mm"}
                if kind == "table+1%":
                    params["remove_support_plane"] = True
                pts = sc.apply(Tq, canon) / (1000.0 if kind == "metres" else 1.0)
                vote_recall.save_analysed_scan(path, pts, params)
            made.append((part.name, path))
    return made


def _replay(
    rows: dict[str, dict[str, float]], checked: int, registered: int
) -> tuple[list[str], str | None]:
    """identify's registered clouds under a policy, and its top hit (None when a cloud
    it registers was not registered here)."""
    keys = sorted(rows, key=lambda k: rows[k]["rank"])
    head = sorted(keys[:checked], key=lambda k: (-rows[k]["score"], rows[k]["rank"]))
    reg = (head + keys[checked:])[:registered]
    if any("distance" not in rows[k] for k in reg):
        return reg, None
    return reg, min(reg, key=lambda k: (rows[k]["distance"], k))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--state", type=Path, required=True, help="a bench/scans.py --state DIR")
    ap.add_argument("--set", choices=["bench", "views"], default="bench")
    args = ap.parse_args()
    index, part_id = vote_recall.library_index(args.state, parts_only=False)
    store = DirectoryStore(args.state / "data")
    scans = (
        _bench_scans(args.state)
        if args.set == "bench"
        else vote_recall._scans(args.state, 3, 7)  # bench/vote_recall.py's defaults
    )
    cache = args.state / f"candidate-counts-{args.set}.pkl"
    # scan -> cloud -> its numbers (every voted cloud: rank, votes, score; the
    # registered: distance, support, visible)
    done: dict[str, dict[str, dict[str, float]]] = (
        pickle.loads(cache.read_bytes()) if cache.exists() else {}
    )
    right_of: dict[str, str] = {}
    for name, path in scans:
        right_of[path.stem] = right = part_id[name]
        if path.stem in done:
            continue
        rows: dict[str, dict[str, float]] = {}
        z = np.load(path)
        fs = decode_feature_set(z["features"])
        assert fs is not None
        q = query_entry(fs, z["points"])
        short = index.shortlist(q, VOTED)
        checks = {}
        for rank, (key, votes) in enumerate(short):
            checks[key] = c = coarse_check(q, index.entry(key), votes)
            rows.setdefault(key, {}).update(rank=rank, votes=votes, score=c.score)
        by_check = sorted(rows, key=lambda k: (-rows[k]["score"], rows[k]["rank"]))
        want = set(by_check[:REGISTERED]) | {k for k, _ in short[:REGISTERED]}
        want |= {right} & set(rows)
        for key in sorted(want, key=lambda k: rows[k]["rank"]):
            if "distance" in rows[key]:
                continue
            model = load_features(store, key)
            starts = [(p.rotation, p.translation) for p in checks[key].poses]
            reg = search_around(fs, model, register(fs, model, starts=starts))
            d, vis = match_distance(fs, model, reg)
            rows[key].update(
                distance=d,
                support=reg.support_residual,
                visible=vis.rms if vis is not None else np.nan,
            )
        done[path.stem] = rows
        cache.write_bytes(pickle.dumps(done))
        print(f"  {path.stem}: registered {len(want)} of {len(short)} voted", flush=True)

    stems = [p.stem for _, p in scans]
    print(
        f"\n| checked / registered ({len(stems)} scans, {len(index)} clouds) | part first "
        "| part registered | misses (not replayed) |"
    )
    print("|---|---|---|---|")
    for checked, registered in POLICIES:
        first = inreg = 0
        misses = []
        for stem in stems:
            reg, top = _replay(done[stem], checked, registered)
            first += top == right_of[stem]
            inreg += right_of[stem] in reg
            if top != right_of[stem]:
                misses.append(stem if top is not None else f"({stem})")
        print(f"| {checked} / {registered} | {first} | {inreg} | {' '.join(misses)} |")

    def where(stem: str) -> str:
        rows, right = done[stem], right_of[stem]
        if right not in rows:
            return f"not among the {VOTED} voted"
        r = rows[right]
        reg, top = _replay(rows, VOTED, 6)
        if right not in reg:
            return f"voted {r['rank'] + 1}, not among the 6 checked best"
        w = rows[top] if top is not None else {}
        return (
            f"registered, distance {r['distance']:.3f} (support {r['support']:.3f}, "
            f"visible {r['visible']:.3f}) against {w.get('distance', np.nan):.3f} "
            f"(support {w.get('support', np.nan):.3f}, visible {w.get('visible', np.nan):.3f})"
        )

    print("\nmisses at 24 / 6:")
    for stem in stems:
        _, top = _replay(done[stem], VOTED, 6)
        if top != right_of[stem]:
            print(f"  {stem}: {where(stem)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
