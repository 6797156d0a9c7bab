"""Feature sets, correspondences and partial matching."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy import sparse
from scipy.sparse.linalg import expm_multiply

from hks import AnalysisParams, analyze_points
from hks.correspondences import match_features
from hks.errors import HKSError
from hks.farthest_points import farthest_point_sample
from hks.feature_sets import FeatureSet, features_of
from hks.part_index import PartIndex, model_entry, query_entry
from hks.partial import partial_distance, rank_partial, sample_correspondences
from hks.registration import register
from hks.small_time import small_time_signature
from synthetic import scans, shapes
from synthetic.scans import add_noise, plane_cut

PARAMS = AnalysisParams(n_eigenpairs=60)
CORNERS = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))
NOISE = 0.005


def l_part(n: int, seed: int) -> np.ndarray:
    """An L-shaped union of two boxes (no rotational symmetry), uniform by area.

    Each box's surface is sampled at one density and the points inside the other
    box dropped: exactly the surface of the union.
    """
    rng = np.random.default_rng(seed)
    a_size, b_size = np.array([2.0, 1.0, 0.4]), np.array([0.4, 1.0, 1.2])
    a_at, b_at = np.zeros(3), np.array([-0.8, 0.0, 0.79])

    def area(s: np.ndarray) -> float:
        return float(2 * (s[0] * s[1] + s[1] * s[2] + s[0] * s[2]))

    def inside(p: np.ndarray, size: np.ndarray, at: np.ndarray) -> np.ndarray:
        return np.all(np.abs(p - at) < size / 2, axis=1)

    na = round(1.3 * n * area(a_size) / (area(a_size) + area(b_size)))
    pa = shapes.box(na, size=tuple(a_size), seed=seed) + a_at
    pb = shapes.box(round(1.3 * n) - na, size=tuple(b_size), seed=seed + 1) + b_at
    pts = np.vstack([pa[~inside(pa, b_size, b_at)], pb[~inside(pb, a_size, a_at)]])
    return pts[rng.permutation(pts.shape[0])[:n]]


def noisy(p: np.ndarray, seed: int) -> np.ndarray:
    return add_noise(p, NOISE, seed=seed + 99)


@pytest.fixture(scope="module")
def library():
    clouds = {
        "cube": shapes.cube(3000, seed=0),
        "sphere": shapes.sphere(3000, seed=0),
        "cylinder": shapes.cylinder(3000, seed=0),
        "torus": shapes.torus(3000, seed=0),
        "box": shapes.box(3000, size=(2.0, 1.0, 1.0), seed=0),
        "L": l_part(3000, 0),
    }
    out = {}
    for name, pts in clouds.items():
        res = analyze_points(noisy(pts, 0), PARAMS)
        out[name] = (res, features_of(res))
    return out


def margin(d: dict[str, float], name: str) -> float:
    """How much farther the nearest wrong model is than the right one (0: a tie)."""
    return min(v for k, v in d.items() if k != name) / d[name] - 1.0


def test_limited_view_matches_the_full_cube(library):
    p = shapes.cube(4500, seed=1)
    p = noisy(p[p[:, 0] > -0.3], 1) @ scans.random_rotation(1).T
    f = features_of(analyze_points(p, PARAMS))
    assert f.near_boundary.any()  # the cut is seen
    d = {name: partial_distance(f, full) for name, (_, full) in library.items()}
    assert min(d, key=d.__getitem__) == "cube"
    print(f"limited-view cube: residual {d['cube']:.2f}, margin {margin(d, 'cube'):.2f}")
    # measured: residual 0.06 (scan spacings), the next model 20x farther
    assert margin(d, "cube") > 5.0
    # the pose-free descriptor distance is kept (to shortlist); it is much weaker
    dd = {
        name: partial_distance(f, full, method="descriptor") for name, (_, full) in library.items()
    }
    assert all(np.isfinite(v) for v in dd.values())


@pytest.mark.parametrize("seed", [1, 2])
def test_plane_cut_part_matches_its_model(library, seed):
    p = noisy(l_part(4000, seed), seed) @ scans.random_rotation(seed).T
    f = features_of(analyze_points(plane_cut(p, 0.3, seed=seed), PARAMS))
    d = {name: partial_distance(f, full) for name, (_, full) in library.items()}
    assert min(d, key=d.__getitem__) == "L"
    print(f"cut L seed {seed}: residual {d['L']:.2f}, margin {margin(d, 'L'):.2f}")
    assert margin(d, "L") > 3.0  # measured 8.4 and 11.0 (residual 0.08)
    fulls = [full for _, full in library.values()]
    order, dist = rank_partial(f, fulls)
    assert list(library)[order[0]] == "L" and np.all(np.diff(dist) >= 0)
    so, sd = rank_partial(f, fulls, shortlist=3)
    # registered: the 3 best-voted of the clouds that can hold the piece; the torus
    # (0.72 thick) cannot hold a piece of the L (1.0 thick, hks.part_index.width)
    index = PartIndex({name: model_entry(full) for name, (_, full) in library.items()})
    holders = [k for k, v in zip(index.keys, index.votes(query_entry(f)), strict=True) if v > 0]
    assert "torus" not in holders and "L" in holders
    assert np.count_nonzero(np.isfinite(sd)) == min(3, len(holders))
    assert {list(library)[i] for i in so[np.isfinite(sd)]} <= set(holders)
    assert np.all(np.diff(sd[np.isfinite(sd)]) >= 0)


def test_partial_correspondences_on_a_cropped_copy(library):
    res_full, full = library["L"]
    P = res_full.cloud.points
    rot = scans.random_rotation(7)
    shift = np.array([3.0, -1.0, 0.5])
    s = P @ np.random.default_rng(7).standard_normal(3)
    keep = np.flatnonzero(s > np.quantile(s, 0.35))
    res_part = analyze_points(P[keep] @ rot.T + shift, PARAMS)
    part = features_of(res_part)
    reg = register(part, full)
    # truth: a crop point x (analysed frame of the crop) came from full point P[keep[i]]
    src = res_part.cloud.points + res_part.cloud.offset  # = P[keep] @ rot.T + shift
    truth = (src - shift) @ rot  # back in the full cloud's analysed frame
    mapped = res_part.cloud.points @ reg.rotation.T + reg.translation
    err = np.linalg.norm(mapped - truth, axis=1)
    spacing = math.sqrt(float(res_full.mass.mean()))
    assert np.median(err) < 0.5 * spacing and err.max() < 2.0 * spacing
    assert reg.residual < 0.5 and reg.overlap > 0.9
    c = reg.correspondences
    assert len(c) >= 3 and np.all((c.score > 0) & (c.score <= 1))
    # every correspondence pairs a crop feature with a full feature near its true place
    near = np.linalg.norm(truth[c.a_index] - P[c.b_index], axis=1)
    assert np.all(near < 5.0 * spacing)
    # dense: the crop's sample points, each with a model point next to its true place
    dense = sample_correspondences(part, full, reg)
    assert len(dense) > 0.9 * part.sample.shape[0]
    near = np.linalg.norm(truth[dense.a_index] - P[dense.b_index], axis=1)
    assert np.median(near) < 1.5 * full.sample_spacing
    again = register(part, full)
    np.testing.assert_array_equal(reg.rotation, again.rotation)


def test_corners_map_to_corners_on_a_rotated_resampled_copy(library):
    res_a, fa = library["cube"]
    rot = scans.random_rotation(4)
    res_b = analyze_points(noisy(shapes.cube(3500, seed=4), 4) @ rot.T, PARAMS)
    fb = features_of(res_b)
    fa_max = _maxima_only(fa)
    fb_max = _maxima_only(fb)
    c = match_features(fa_max, fb_max)
    assert len(c) >= 4
    xa = res_a.cloud.points[c.a_index]  # centred by cleaning; the offset is ~0.01
    xb = res_b.cloud.points[c.b_index] @ rot  # back to the cube frame
    near_a = np.linalg.norm(xa[:, None] - CORNERS[None], axis=2).min(axis=1) < 0.2
    near_b = np.linalg.norm(xb[:, None] - CORNERS[None], axis=2).min(axis=1) < 0.25
    assert near_a.sum() >= 3
    assert np.all(near_b[near_a])  # every corner feature maps to a corner
    assert np.all((c.score > 0) & (c.score <= 1))
    again = match_features(fa_max, fb_max)
    np.testing.assert_array_equal(c.a_index, again.a_index)
    np.testing.assert_array_equal(c.b_index, again.b_index)


def _maxima_only(f: FeatureSet) -> FeatureSet:
    return f.subset(f.sign > 0)


def test_feature_set_round_trip_and_invariants(library):
    _, f = library["L"]
    assert set(np.unique(f.sign).tolist()) <= {-1, 1} and (f.sign < 0).any()
    assert f.sample.shape[1] == 3 and math.isfinite(f.spacing)
    g = FeatureSet.from_arrays(f.as_arrays())
    for k, v in f.as_arrays().items():
        np.testing.assert_array_equal(v, g.as_arrays()[k], err_msg=k)
    assert register(f, g).residual < 1e-6  # a cloud lies on itself
    with pytest.raises(HKSError):
        partial_distance(f, g, method="nope")  # type: ignore[arg-type]


def test_coarse_clouds_still_register():
    # 300 points on a sphere: features too coarse for any triangle to agree
    p = shapes.sphere(300, seed=1)
    coarse = AnalysisParams(n_eigenpairs=20)
    f = features_of(analyze_points(p, coarse))
    g = features_of(analyze_points(p @ scans.random_rotation(2).T, coarse))
    assert register(f, g).residual < 0.1


def test_farthest_point_sample_is_pose_free():
    p = shapes.torus(600, seed=2)
    rot = scans.random_rotation(3)
    a = farthest_point_sample(p, 50)
    b = farthest_point_sample(p @ rot.T + 5.0, 50)
    np.testing.assert_array_equal(a, b)
    assert len(set(a.tolist())) == 50


def test_chebyshev_small_times_match_expm_multiply(sphere_analysis):
    res = sphere_analysis(2000, 30)
    op = res.operator
    m = np.asarray(op.M.diagonal())
    t = np.array([2.0, 4.0, 8.0]) * op.t
    c = np.array([0, 17, 999])
    got = small_time_signature(op.L, m, c, t)
    d = 1.0 / np.sqrt(m)
    S = sparse.diags(d) @ op.L @ sparse.diags(d)
    X = np.zeros((m.shape[0], c.shape[0]))
    X[c, np.arange(c.shape[0])] = 1.0
    ref = np.column_stack(
        [
            np.log(4 * math.pi * tk * expm_multiply(-tk * S, X)[c, np.arange(c.shape[0])] / m[c])
            for tk in t
        ]
    )
    np.testing.assert_allclose(got, ref, atol=1e-6)
