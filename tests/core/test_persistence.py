"""0-dim persistence of superlevel sets, the gap cut, tracking, and the cube's corners."""

from __future__ import annotations

import functools
import itertools
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from hks import AnalysisParams, analyze_points
from hks.errors import HKSError
from hks.persistence import (
    largest_gap_count,
    merge_sweep,
    persistence_diagram,
    persistent_maxima,
    smooth_on_graph,
    symmetric_graph,
    track_maxima,
)
from hks.refinement import refine_maxima
from hks.shape_analysis import maxima_of
from synthetic import shapes

CORNERS = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))


def path_graph(n: int) -> sparse.csr_matrix:
    i = np.arange(n - 1)
    return symmetric_graph(sparse.coo_matrix((np.ones(n - 1), (i, i + 1)), shape=(n, n)))


def test_path_by_hand():
    v = np.array([0.0, 3.0, 1.0, 2.0, 0.5, 4.0])
    dg = persistence_diagram(v, path_graph(6))
    assert dg.maxima.tolist() == [5, 1, 3]
    assert dg.persistence[0] == np.inf and dg.death[0] == -np.inf
    np.testing.assert_allclose(dg.persistence[1:], [2.5, 1.0])
    assert dg.saddle.tolist() == [-1, 4, 2]
    assert dg.merged_into.tolist() == [-1, 5, 1]
    assert dg.value_range == 4.0


def test_directed_knn_is_symmetrised():
    # 0 lists 1 but 1 does not list 0: in a directed kNN both look like maxima
    nb = np.array([[1], [2], [1]])
    v = np.array([1.0, 0.9, 0.0])
    dg = persistence_diagram(v, nb)
    assert dg.maxima.tolist() == [0]


def test_plateau_and_ties_are_deterministic():
    v = np.ones(5)
    dg = persistence_diagram(v, path_graph(5))
    assert dg.maxima.tolist() == [0]  # ties broken by index, one maximum per component


@settings(max_examples=60, deadline=None)
@given(st.integers(min_value=2, max_value=60), st.integers(min_value=0, max_value=10_000))
def test_invariants_on_random_graphs(n, seed):
    rng = np.random.default_rng(seed)
    k = min(3, n - 1)
    nb = np.array([rng.choice(np.delete(np.arange(n), i), size=k, replace=False) for i in range(n)])
    v = rng.standard_normal(n).round(1)  # rounding makes ties
    g = symmetric_graph(nb)
    dg = persistence_diagram(v, g)
    n_comp = connected_components(g, directed=False)[0]
    assert np.all(dg.persistence >= 0)
    assert np.count_nonzero(np.isinf(dg.persistence)) == n_comp
    assert dg.birth[0] == v.max()
    assert np.all(np.diff(dg.persistence) <= 0)
    # births are exactly the vertices that beat every neighbour (value, then lower index)
    order = np.lexsort((np.arange(n), -v))
    rank = np.empty(n, dtype=int)
    rank[order] = np.arange(n)
    is_max = [
        all(rank[i] < rank[j] for j in g.indices[g.indptr[i] : g.indptr[i + 1]]) for i in range(n)
    ]
    assert sorted(dg.maxima.tolist()) == np.flatnonzero(is_max).tolist()
    again = persistence_diagram(v, nb)
    np.testing.assert_array_equal(dg.maxima, again.maxima)
    np.testing.assert_array_equal(dg.persistence, again.persistence)
    # ToMATo with a finite tau keeps exactly the maxima with persistence >= tau
    tau = 0.5
    roots, _, _ = merge_sweep(v, g, tau=tau)
    assert set(np.unique(roots).tolist()) == set(dg.maxima[dg.persistence >= tau].tolist())


def test_largest_gap_and_cuts():
    p = np.array([np.inf, 5.0, 4.9, 4.8, 0.1, 0.05])
    assert largest_gap_count(p) == 4
    assert largest_gap_count(np.array([np.inf])) == 1
    assert largest_gap_count(np.array([])) == 0
    v = np.array([0.0, 3.0, 1.0, 2.0, 0.5, 4.0])
    dg = persistence_diagram(v, path_graph(6))
    assert persistent_maxima(dg, min_persistence=2.0).maxima.tolist() == [5, 1]
    assert persistent_maxima(dg, min_persistence=0.5, relative=True).maxima.tolist() == [5, 1]
    assert persistent_maxima(dg, limit=1).maxima.tolist() == [5]
    assert len(persistent_maxima(dg, cut="gap")) >= 1
    with pytest.raises(HKSError):
        persistent_maxima(dg, cut="nope")
    with pytest.raises(HKSError):
        persistence_diagram(np.array([0.0, np.nan]), path_graph(2))


def test_smoothing_averages_and_keeps_constants():
    g = path_graph(5)
    np.testing.assert_allclose(smooth_on_graph(np.full(5, 2.0), g, steps=3), 2.0)
    s = smooth_on_graph(np.array([0.0, 0.0, 3.0, 0.0, 0.0]), g)
    np.testing.assert_allclose(s, [0.0, 1.0, 1.0, 1.0, 0.0])


CUBE_SEEDS = (0, 1, 2, 3, 4)


@functools.lru_cache(maxsize=len(CUBE_SEEDS))
def noisy_cube_analysis(seed: int):
    """Cube of edge 2, 10k random surface points, noise sigma = 1 % of the edge.

    Before sub-sample refinement the worst corner was 0.05-0.10 away depending on
    the seed (0.101 on seeds 0 and 2): the nearest *sample* to some corner is
    more than 0.06 away in most draws.
    """
    rng = np.random.default_rng(seed)
    pts = shapes.cube(10_000, edge=2.0, seed=seed) + rng.normal(0.0, 0.02, (10_000, 3))
    return pts, analyze_points(pts, AnalysisParams(n_eigenpairs=60))


@pytest.fixture(scope="module")
def noisy_cube():
    return noisy_cube_analysis(1)


def large_t_index(times: np.ndarray) -> int:
    """'Large t': three quarters of the way up the default log-spaced range.

    The corners are the persistent maxima from about a quarter of the range up
    to its end (measured: the 8-th/9-th persistence ratio is ~100 over that
    whole span); three quarters sits well inside it.
    """
    return round(0.75 * (times.shape[0] - 1))


@pytest.mark.parametrize("seed", CUBE_SEEDS)
def test_cube_corners_are_the_eight_persistent_maxima(seed):
    _pts, res = noisy_cube_analysis(seed)
    mx = maxima_of(res, track=False)
    assert mx.scale == large_t_index(res.times)
    xyz = mx.position[:8] + res.cloud.offset  # back in input coordinates
    dist = np.linalg.norm(xyz[:, None, :] - CORNERS[None], axis=2)
    assert len(set(dist.argmin(axis=1).tolist())) == 8  # one per corner
    worst = float(dist.min(axis=1).max())
    print(f"seed {seed}: worst corner {worst:.3f}")  # measured 0.020-0.037 on seeds 0-9
    assert worst <= 0.06  # 3 % of the edge
    assert mx.kinds[:8] == ["corner"] * 8
    p9 = mx.persistence[8] if len(mx) > 8 else 0.0
    assert p9 < 0.05 * mx.persistence[7]
    assert largest_gap_count(mx.persistence) == 8
    assert len(maxima_of(res, cut="gap", refine=False, track=False)) == 8


def test_refined_positions_beat_the_samples(noisy_cube):
    _pts, res = noisy_cube
    mx = maxima_of(res, limit=8, track=False)
    unrefined = maxima_of(res, limit=8, refine=False, track=False)
    np.testing.assert_array_equal(mx.point_index, unrefined.point_index)
    np.testing.assert_array_equal(unrefined.position, res.cloud.points[mx.point_index])
    assert np.all(unrefined.snap == -1)

    def err(m):
        d = np.linalg.norm(m.position[:, None] + res.cloud.offset - CORNERS[None], axis=2)
        return d.min(axis=1)

    assert err(mx).max() < err(unrefined).max()
    assert err(mx).mean() < 0.6 * err(unrefined).mean()


def test_maxima_records_and_scale_ranges(noisy_cube):
    pts, res = noisy_cube
    mx = maxima_of(res, limit=3)
    rec = mx.records(res.cloud)
    assert [r["point_index"] for r in rec] == mx.point_index.tolist()
    assert rec[0]["persistence"] is None and rec[1]["persistence"] > 0
    for r in rec:
        assert r["input_index"] == res.cloud.input_index[r["point_index"]]
        assert np.linalg.norm(np.asarray(r["xyz"]) - pts[r["input_index"]]) < 0.2
        lo, hi = r["scale_range"]
        assert lo <= mx.time <= hi  # the corners persist over most of the range
        assert hi / lo > 10
    json.dumps(rec)
    one = maxima_of(res, kind="one_ring", limit=5, refine=False, track=False)
    assert np.all(np.diff(one.value) <= 0) and len(one) == 5
    with pytest.raises(HKSError):
        maxima_of(res, scale=1, t=1.0)
    with pytest.raises(HKSError):
        maxima_of(res, kind="nope")  # type: ignore[arg-type]


def test_refine_recovers_a_known_apex_on_a_plane():
    # a paraboloid peak at an off-sample point of a noisy plane, no sharp feature
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, (4000, 2))
    pts = np.column_stack([xy, rng.normal(0.0, 0.002, 4000)])
    apex = np.array([0.123, -0.071, 0.0])
    h = 1.0 - ((pts[:, :2] - apex[:2]) ** 2).sum(axis=1)
    top = np.array([int(np.argmax(h))])
    pos, snap = refine_maxima(pts, h, top)
    assert np.linalg.norm(pos[0] - apex) < 0.005
    assert snap.tolist() == [1]  # a smooth surface: the normal from the geometry
    pos0, snap0 = refine_maxima(pts, h, top, snap=False)
    assert snap0.tolist() == [0] and np.linalg.norm(pos0[0, :2] - apex[:2]) < 0.005


def test_smooth_tips_stay_on_the_surface():
    # an ellipsoid's HKS maxima are its two tips; the corner snap must not fire
    p = shapes.sphere(4000, seed=5) * np.array([2.0, 1.0, 1.0])
    res = analyze_points(p, AnalysisParams(n_eigenpairs=40))
    mx = maxima_of(res, limit=2, track=False)
    xyz = mx.position + res.cloud.offset
    tips = np.array([[2.0, 0.0, 0.0], [-2.0, 0.0, 0.0]])
    assert np.linalg.norm(xyz[:, None] - tips[None], axis=2).min(axis=1).max() < 0.05
    assert np.abs(((xyz / [2.0, 1.0, 1.0]) ** 2).sum(axis=1) - 1.0).max() < 0.02
    assert mx.kinds == ["surface", "surface"]


def test_cube_corner_tracks_span_most_scales(noisy_cube):
    pts, res = noisy_cube
    g = symmetric_graph(res.neighbors)
    H = smooth_on_graph(res.signature[:, ::5], g, steps=1, weights=res.mass)
    tracks = track_maxima(H, g, min_persistence=0.05)
    top = tracks[:8]
    xyz = pts[res.cloud.input_index[[t.point for t in top]]]
    dist = np.linalg.norm(xyz[:, None, :] - CORNERS[None], axis=2)
    assert len(set(dist.argmin(axis=1).tolist())) == 8
    assert min(t.length for t in top) >= 0.6 * H.shape[1]
    assert all(t.scales[0] <= t.scales[-1] for t in tracks)
