"""Scans in pieces (hks.fragments), scan preparation (hks.scanprep), determinism."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hks import AnalysisParams, analyze_points
from hks.cleaning import robust_spacing
from hks.errors import HKSError
from hks.fragments import component_rule, split_parts
from hks.laplacian import estimate_operator
from hks.scanprep import find_support_plane, isolated_points, to_canonical_units
from synthetic import csg, parts, shapes
from synthetic.scanner import add_table, random_direction, single_view

ROOT = Path(__file__).resolve().parents[2]


def _pieces() -> np.ndarray:
    """A sphere of 2000 points and islands of 8, 30 and 400 points far from it."""
    rng = np.random.default_rng(0)
    parts = [shapes.sphere(2000, seed=1)]
    for m, at in ((8, 5.0), (30, 9.0), (400, 13.0)):
        parts.append(shapes.sphere(m, seed=m) * (0.05 * np.sqrt(m)) + [at, 0.0, 0.0])
    return np.vstack(parts) + rng.normal(0, 1e-4, (2438, 3))


def test_component_rule_drops_what_is_below_the_size_and_always_keeps_the_largest() -> None:
    pts = _pieces()
    op = estimate_operator(pts)
    rule = component_rule(op.L, min_points=50, min_fraction=0.0)
    assert rule.sizes.tolist()[:2] == [2000, 400]
    assert sorted(rule.dropped_sizes.tolist()) == [8, 30]
    assert int(rule.keep.sum()) == 2400
    assert "dropped 2 small connected components" in (rule.warning() or "")
    largest = component_rule(op.L, keep="largest")
    assert int(largest.keep.sum()) == 2000 and largest.keep[:2000].all()
    none = component_rule(op.L, min_points=1, min_fraction=0.0)
    assert none.warning() is None and none.keep.all()


def test_pipeline_drops_tiny_islands_and_maps_their_points() -> None:
    pts = _pieces()
    r = analyze_points(pts, AnalysisParams(n_eigenpairs=20, n_scales=8))
    frag = r.diagnostics["fragments"]
    # 8 points have no 8th neighbour in their island: isolated points, dropped first
    assert r.diagnostics["preparation"]["isolated_points"] == 8
    assert frag["n_dropped"] == 1 and frag["n_dropped_points"] == 30
    assert r.cloud.n_points == 2400
    assert r.diagnostics["components"] == 2  # the sphere and the 400-point island
    assert np.all(np.isfinite(r.signature)) and r.eigenvalues.min() >= 0
    assert r.input_map is not None and r.input_map.shape == (pts.shape[0],)
    assert r.input_map.max() < r.cloud.n_points


def test_support_plane_is_removed_but_a_face_of_the_part_is_not() -> None:
    rng = np.random.default_rng(2)
    surface = csg.sample_part(csg.part("l_bracket", 0), 30000, seed=1, pose=False)
    up = np.array([0.0, 0.0, 1.0])
    view = single_view(surface, up + 0.3 * random_direction(rng), rng)
    on_table = add_table(view, up, rng)
    spacing = robust_spacing(on_table)
    plane = find_support_plane(on_table, spacing)
    assert plane.n_removed > 0.8 * (on_table.shape[0] - view.shape[0]), plane.reason
    assert plane.normal is not None and float(plane.normal @ up) > 0.99
    # at most the bracket's contact rim goes with the table
    assert np.count_nonzero(plane.removed[: view.shape[0]]) < 0.05 * view.shape[0]
    # the same view without the table: its big base face is the largest plane, and stays
    assert find_support_plane(view, robust_spacing(view)).n_removed == 0
    # a complete cube: every face is a plane with the cube on one side
    cube = shapes.cube(6000, seed=4)
    assert find_support_plane(cube, robust_spacing(cube)).n_removed == 0


def test_split_parts_makes_a_part_of_each_component_above_the_size() -> None:
    pts = _pieces()
    op = estimate_operator(pts)
    split = split_parts(op.L, min_points=300, min_fraction=0.0)
    assert split.sizes.tolist() == [2000, 400] and split.n_parts == 2
    assert sorted(split.dropped_sizes.tolist()) == [8, 30]
    assert (split.labels[:2000] == 0).all() and np.count_nonzero(split.labels == 1) == 400
    assert np.count_nonzero(split.labels == -1) == 38
    assert any("made no part" in w for w in split.warnings())
    # a fraction of the scan counts too; the largest is a part whatever the size
    assert split_parts(op.L, min_points=1, min_fraction=0.5).n_parts == 1
    assert split_parts(op.L, min_points=10_000).sizes.tolist() == [2000]
    capped = split_parts(op.L, min_points=1, min_fraction=0.0, max_parts=2)
    assert capped.n_parts == 2 and capped.capped == 2
    assert any("only the 2 largest" in w for w in capped.warnings())


def _two_parts_on_a_table(rng: np.random.Generator) -> tuple[np.ndarray, int, int]:
    """An L-bracket and a hex nut side by side on a table, seen from above."""
    bracket = csg.sample_part(csg.part("l_bracket", 0), 20000, seed=1, pose=False)
    nut = csg.sample_part(csg.part("hex_nut", 0), 12000, seed=2, pose=False)
    at = np.array([bracket[:, 0].max() + 0.6, 0.0, bracket[:, 2].min()])
    nut = nut - [nut[:, 0].min(), 0.0, nut[:, 2].min()] + at
    up = np.array([0.0, 0.0, 1.0])
    a = single_view(bracket, up + 0.2 * random_direction(rng), rng)
    b = single_view(nut, up + 0.2 * random_direction(rng), rng)
    return add_table(np.vstack([a, b]), up, rng), a.shape[0], b.shape[0]


def test_split_scan_of_two_parts_on_a_table_gives_each_part_in_the_same_order() -> None:
    from hks.pipeline import split_scan

    scan, n_a, n_b = _two_parts_on_a_table(np.random.default_rng(3))
    params = AnalysisParams(remove_support_plane=True, keep_parts="separate")
    split = split_scan(scan, params)
    assert split.preparation["support_plane"]["removed_points"] > 0
    assert len(split.points) == 2, split.split.as_dict()
    # the bracket first (larger), then the nut; each part holds its own points only
    rows_a, rows_b = split.rows
    assert rows_a.max() < n_a <= rows_b.min() and rows_b.max() < n_a + n_b
    assert 0.9 * n_a <= rows_a.size and 0.9 * n_b <= rows_b.size
    # in the input's frame: a part's points are its rows of the scan
    assert np.allclose(split.points[1], scan[rows_b], atol=1e-9)
    again = split_scan(scan, params)
    assert all(np.array_equal(x, y) for x, y in zip(split.points, again.points, strict=True))
    # one analysis cannot hold separate parts: the pipeline says where to go
    with pytest.raises(HKSError, match="split_scan"):
        analyze_points(scan, params)


def test_isolated_points_and_units() -> None:
    pts = shapes.sphere(2000, seed=5)
    speckle = np.array([[4.0, 0.0, 0.0], [0.0, -6.0, 1.0]])
    both = np.vstack([pts, speckle])
    lonely = isolated_points(both, robust_spacing(both))
    assert lonely[-2:].all() and not lonely[:-2].any()
    metres, f = to_canonical_units(pts, "m")
    assert f == 1000.0 and np.allclose(metres, 1000.0 * pts)
    assert to_canonical_units(pts, "in")[1] == 25.4
    assert to_canonical_units(pts, None)[0] is pts
    with pytest.raises(ValueError, match="unknown units"):
        to_canonical_units(pts, "furlong")
    r_mm = analyze_points(pts * 1000.0, AnalysisParams(n_eigenpairs=20, n_scales=8))
    r_m = analyze_points(pts, AnalysisParams(n_eigenpairs=20, n_scales=8, units="m"))
    assert r_m.diagnostics["preparation"]["units"] == "mm"
    assert np.allclose(r_m.eigenvalues, r_mm.eigenvalues, rtol=1e-9, atol=1e-15)


_HASH_SCRIPT = """
import hashlib, json, sys
import numpy as np
from hks import AnalysisParams, analyze_points
from hks.shape_analysis import analyse_shape
from jobs.artifacts import shape_analysis_arrays
pts = np.load(sys.argv[1])
r = analyze_points(pts, AnalysisParams(n_scales=16))  # 100 eigenpairs: BLAS-sized work
arrays = {"eigenvalues": r.eigenvalues, "eigenvectors": r.eigenvectors, "signature": r.signature}
arrays.update(shape_analysis_arrays(analyse_shape(r)))
h = {k: hashlib.sha256(np.ascontiguousarray(v).tobytes()).hexdigest() for k, v in arrays.items()}
print(json.dumps(h, sort_keys=True))
"""


@pytest.mark.slow
def test_same_cloud_same_bits_whatever_the_thread_count(tmp_path: Path) -> None:
    """Every stored array is bit-identical with 1 and 2 BLAS/numba threads.

    Before hks.determinism the eigenvectors (hence everything after) of this
    cloud differed in their last bits between the two (the worker's thread
    count is cores // workers, so it depended on the deployment)."""
    path = tmp_path / "part.npy"
    np.save(path, parts.rounded_box(5000, seed=1, noise=0.005).points)
    out = []
    for threads in ("1", "2"):
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
            env[var] = threads
        run = subprocess.run(
            [sys.executable, "-c", _HASH_SCRIPT, str(path)],
            env=env,
            capture_output=True,
            text=True,
            check=True,
            timeout=600,
        )
        out.append(json.loads(run.stdout.strip().splitlines()[-1]))
    assert out[0].keys() == out[1].keys() and len(out[0]) > 5
    differ = [k for k in out[0] if out[0][k] != out[1][k]]
    assert differ == [], differ
    assert hashlib.sha256(b"").hexdigest() not in out[0].values()
