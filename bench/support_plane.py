"""Can support-plane removal be on by default?  What ``remove_support_plane`` does to
scans with a table under the part, and to scans of parts without one (a false
removal eats a face of the part: a plate *is* a plane).

    python bench/support_plane.py [--views 6] [--instances 2] [--points 30000]

For every generated part family (:mod:`synthetic.csg`, the slotted plate among
them) and a plain plate (a 4 x 3 x 0.2 box), ``--instances`` instances each seen
in ``--views`` single views from random directions of the upper half-space
(:func:`synthetic.scanner.single_view`: a scanner above a part lying on its
base), and the complete sampling: :func:`hks.scanprep.find_support_plane`, as
the pipeline's preparation calls it (the robust spacing of the cleaned points),
on

* ``part only``: the view without a table; any removal is a false one;
* ``on a table``: the view on a table disk (:func:`synthetic.scanner.add_table`,
  1.3 part radii); a removal should take the table and leave the part.

Printed per family: scans, false removals without a table (and the largest share
of the part's points they took), tables removed, and the part's points lost with
a removed table (p95: the complete samplings' bottom faces lie on the table and go
with it, as the contact rim of a view does).  The verdict line says whether a default of *on* would
have eaten a part in these scans.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from hks.cleaning import robust_spacing
from hks.scanprep import find_support_plane
from synthetic import csg, parts
from synthetic.scanner import add_table, random_direction, single_view

UP = np.array([0.0, 0.0, 1.0])


def _surfaces(instances: int, n: int) -> list[tuple[str, np.ndarray]]:
    out = []
    for family in csg.FAMILIES:
        for i in range(instances):
            out.append((family, csg.sample_part(csg.part(family, i), n, seed=i, pose=False)))
    for i in range(instances):
        plate = parts.rounded_box(n, size=(4.0, 3.0, 0.2), fillet_radius=0.0, seed=i).points
        out.append(("plain_plate", plate))
    return out


def _removed(points: np.ndarray) -> np.ndarray:
    return find_support_plane(points, robust_spacing(points)).removed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--instances", type=int, default=2)
    ap.add_argument("--points", type=int, default=30000)
    args = ap.parse_args()
    rng = np.random.default_rng(14)
    rows: dict[str, dict[str, list[float]]] = {}
    t0 = time.perf_counter()
    for family, surface in _surfaces(args.instances, args.points):
        r = rows.setdefault(family, {"false": [], "table": [], "lost": []})
        scans = [surface] + [
            single_view(surface, UP + 0.6 * random_direction(rng), rng) for _ in range(args.views)
        ]
        for view in scans:
            alone = _removed(view)
            r["false"].append(float(np.mean(alone)))
            on_table = add_table(view, UP, rng)
            removed = _removed(on_table)
            n = view.shape[0]
            table = on_table.shape[0] - n
            r["table"].append(float(np.count_nonzero(removed[n:]) / max(table, 1)))
            r["lost"].append(float(np.count_nonzero(removed[:n]) / n))
    print(
        f"support plane on {args.views} views + the complete sampling, {args.instances} "
        f"instances, {args.points} points ({time.perf_counter() - t0:.0f} s)\n"
    )
    print(
        "| family | scans | part only: false removals | largest share taken | "
        "on a table: tables removed (>= 80 % of it) | part's points lost with the table, p95 |"
    )
    print("|---|---|---|---|---|---|")
    any_false = 0
    for family, r in rows.items():
        false = np.asarray(r["false"])
        table = np.asarray(r["table"])
        lost = np.asarray(r["lost"])
        n_false = int(np.count_nonzero(false > 0))
        any_false += n_false
        print(
            f"| {family} | {false.size} | {n_false} | {false.max():.1%} | "
            f"{int(np.count_nonzero(table >= 0.8))} / {table.size} | "
            f"{np.percentile(lost, 95):.1%} |"
        )
    total = sum(len(r["false"]) for r in rows.values())
    verdict = "never ate" if any_false == 0 else f"ate a face of the part in {any_false} of"
    print(f"\nremove_support_plane on by default {verdict} {total} scans without a table")


if __name__ == "__main__":
    main()
