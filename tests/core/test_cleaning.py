"""Cleaning: validation, centring precision, de-duplication with an input-index map."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import pdist

from hks.cleaning import PointCloud, clean_points, robust_spacing
from hks.errors import DegenerateGeometryError, InvalidCloudError, TooFewPointsError


def _surface(n: int, seed: int = 0) -> np.ndarray:
    """Points on a wavy sheet (a surface, not a line), spacing ~ 1/sqrt(n)."""
    rng = np.random.default_rng(seed)
    uv = rng.random((n, 2))
    return np.column_stack([uv, 0.1 * np.sin(3 * uv[:, 0]) * np.cos(2 * uv[:, 1])])


def _check_map(cloud: PointCloud, raw: np.ndarray) -> None:
    idx = cloud.input_index
    assert idx.dtype == np.int64 and idx.shape == (cloud.points.shape[0],)
    assert np.all(np.diff(idx) > 0)
    assert cloud.points.dtype == np.float64 and cloud.points.flags.c_contiguous
    np.testing.assert_allclose(cloud.points + cloud.offset, raw[idx], rtol=1e-15, atol=1e-15)


def test_basic_cloud_is_kept_whole_and_centred():
    raw = _surface(300) + np.array([10.0, -4.0, 2.0])
    cloud = clean_points(raw)
    assert isinstance(cloud, PointCloud)
    assert cloud.n_input == 300 and cloud.n_points == 300
    assert cloud.n_duplicates == 0 and cloud.n_outliers == 0 and cloud.format is None
    assert cloud.warnings == ()
    np.testing.assert_array_equal(cloud.input_index, np.arange(300))
    _check_map(cloud, raw)
    mid = (cloud.points.min(axis=0) + cloud.points.max(axis=0)) / 2
    np.testing.assert_allclose(mid, 0.0, atol=1e-15)
    np.testing.assert_allclose(cloud.offset, (raw.min(axis=0) + raw.max(axis=0)) / 2, rtol=1e-15)


def test_large_offset_keeps_distances_to_1e_9():
    rng = np.random.default_rng(4)
    # local coordinates on a 2^-24 grid: raw = offset + local is exact in float64,
    # so the true distances are known exactly
    local = np.round(_surface(400, 1) * 2**24) / 2**24 * 5.0
    raw = local + np.array([2_345_678.0, 6_543_210.0, 1_000_000.0])
    raw = raw[rng.permutation(len(raw))]
    local = raw - np.array([2_345_678.0, 6_543_210.0, 1_000_000.0])
    cloud = clean_points(raw)
    assert cloud.n_points == 400
    got = pdist(cloud.points)
    want = pdist(local[cloud.input_index])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=0)
    # centred: no coordinate carries the offset any more
    assert np.abs(cloud.points).max() < 5.0
    np.testing.assert_allclose(cloud.points + cloud.offset, raw[cloud.input_index], rtol=1e-15)


def test_float32_input_is_promoted():
    raw = _surface(100).astype(np.float32)
    cloud = clean_points(raw)
    assert cloud.points.dtype == np.float64
    np.testing.assert_allclose(cloud.points + cloud.offset, raw.astype(np.float64), atol=1e-7)


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((10, 2)),
        np.zeros((10, 4)),
        np.zeros(30),
        np.zeros((2, 3, 3)),
        np.array([["a", "b", "c"]] * 40),
        np.zeros((40, 3), dtype=complex),
        [[1, 2, 3], [1, 2]],
    ],
)
def test_wrong_shapes_and_dtypes(bad):
    with pytest.raises(InvalidCloudError, match=r"points"):
        clean_points(bad)


def test_nan_and_inf_are_rejected_with_count_and_first_row():
    raw = _surface(100)
    raw[[12, 50, 51], [0, 2, 1]] = [np.nan, np.inf, -np.inf]
    with pytest.raises(InvalidCloudError) as info:
        clean_points(raw)
    err = info.value
    assert "3 of 100 points" in err.detail and "row 12" in err.detail
    assert err.data == {"n_bad": 3, "first_bad_row": 12}


def test_exact_duplicates_keep_first_occurrence():
    base = _surface(60)
    raw = np.concatenate([base[:10], base, base[::7]])  # rows 0..9 are seen first
    cloud = clean_points(raw)
    assert cloud.n_input == len(raw) and cloud.n_points == 60
    assert cloud.n_duplicates == len(raw) - 60
    np.testing.assert_array_equal(cloud.input_index, np.r_[0:10, 20:70])
    _check_map(cloud, raw)
    assert f"dropped {len(raw) - 60} duplicate points" in cloud.warnings


def test_signed_zero_is_a_duplicate():
    # a bbox of exactly [-1, 1]^3 centres on 0, so +0.0 and -0.0 survive centring as such
    base = np.clip(_surface(40) * 2 - 1, -1, 1)
    base[:2] = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
    raw = np.concatenate([base, [[0.0, -0.0, 0.0], [-0.0, 0.0, -0.0]]])
    cloud = clean_points(raw, dedup_tolerance=0)
    np.testing.assert_array_equal(cloud.offset, 0.0)
    assert cloud.n_duplicates == 1 and cloud.input_index[-1] == 40


def test_near_duplicates_are_dropped_far_ones_kept():
    base = _surface(200, 2)
    spacing = robust_spacing(base)
    rng = np.random.default_rng(5)
    dirs = rng.normal(size=(20, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    near = base[:20] + dirs * 1e-9 * spacing  # well inside 1e-6 * spacing
    far = base[20:40] + dirs * 1e-3 * spacing  # real, if close, samples
    raw = np.concatenate([near, base, far])
    cloud = clean_points(raw)
    assert cloud.n_duplicates == 20
    # the near copies come first, so they are the survivors of their pairs
    np.testing.assert_array_equal(cloud.input_index, np.r_[0:20, 40:220, 220:240])
    cloud0 = clean_points(raw, dedup_tolerance=0)
    assert cloud0.n_duplicates == 0


def test_doubled_cloud_with_jitter_is_fully_deduplicated():
    # every point has a twin, so the plain median nearest-neighbour distance is the jitter
    base = _surface(150, 3)
    rng = np.random.default_rng(6)
    twin = base + rng.normal(size=base.shape) * 1e-12
    raw = np.empty((300, 3))
    raw[0::2], raw[1::2] = base, twin
    cloud = clean_points(raw)
    assert cloud.n_points == 150 and cloud.n_duplicates == 150
    np.testing.assert_array_equal(cloud.input_index, np.arange(0, 300, 2))


@st.composite
def _clouds_with_copies(draw):
    n_base = draw(st.integers(30, 60))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    # a jittered grid: distinct points with nearest neighbours ~1 apart
    side = int(np.ceil(np.sqrt(n_base)))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n_base]
    base = np.column_stack([g + rng.uniform(-0.2, 0.2, g.shape), rng.uniform(-0.2, 0.2, n_base)])
    base = base * draw(st.sampled_from([1e-3, 1.0, 250.0])) + draw(
        st.sampled_from([0.0, 1e6, -3e5])
    )
    copies = draw(st.lists(st.tuples(st.integers(0, n_base - 1), st.booleans()), max_size=40))
    scale = float(np.median(pdist(base)))  # any length ~ the cloud size works for jitter
    rows, owner = [base], list(range(n_base))
    for i, exact in copies:
        jitter = 0.0 if exact else rng.normal(size=3) * 1e-13 * scale
        rows.append(base[i] + jitter)
        owner.append(i)
    raw = np.concatenate([np.atleast_2d(r) for r in rows])
    perm = rng.permutation(len(raw))
    return raw[perm], np.asarray(owner)[perm], n_base


@settings(max_examples=60, deadline=None)
@given(_clouds_with_copies())
def test_dedup_property_first_occurrence_of_each_point(case):
    raw, owner, n_base = case
    cloud = clean_points(raw, min_points=10)
    first = np.array(sorted(int(np.flatnonzero(owner == i)[0]) for i in range(n_base)))
    np.testing.assert_array_equal(cloud.input_index, first)
    assert cloud.n_duplicates == len(raw) - n_base
    assert cloud.n_input == len(raw)
    np.testing.assert_allclose(cloud.points + cloud.offset, raw[first], rtol=1e-15, atol=1e-12)


def test_all_identical_points():
    with pytest.raises(DegenerateGeometryError, match=r"^all 50 points are identical$"):
        clean_points(np.tile([[1e6, 2.0, -3.0]], (50, 1)))


@pytest.mark.parametrize("offset", [0.0, 1e6])
def test_collinear_points(offset):
    t = np.random.default_rng(0).random(100)
    raw = np.outer(t, [1.0, -2.0, 0.5]) * 7 + offset
    with pytest.raises(DegenerateGeometryError, match=r"collinear"):
        clean_points(raw)


def test_plane_is_a_surface():
    rng = np.random.default_rng(1)
    uv = rng.random((100, 2))
    raw = np.column_stack([uv, np.zeros(100)]) @ np.linalg.qr(rng.normal(size=(3, 3)))[0]
    assert clean_points(raw).n_points == 100


def test_too_few_points_before_and_after_cleaning():
    with pytest.raises(TooFewPointsError) as info:
        clean_points(_surface(20))
    assert info.value.n_points == 20 and info.value.required == 30
    raw = np.tile(_surface(12), (5, 1))  # 60 rows, 12 distinct points
    with pytest.raises(TooFewPointsError, match=r"12 points after cleaning.*of 60") as info:
        clean_points(raw)
    assert (info.value.n_points, info.value.required) == (12, 30)
    assert clean_points(raw, min_points=12).n_points == 12
    with pytest.raises(TooFewPointsError, match=r"no points"):
        clean_points(np.empty((0, 3)))


def test_max_points_limit():
    with pytest.raises(InvalidCloudError, match=r"^the cloud has 300 points; the limit is 299$"):
        clean_points(_surface(300), max_points=299)
    assert clean_points(_surface(300), max_points=300).n_points == 300


def test_huge_but_finite_coordinates():
    # 1e30 squared is 1e60: still fine, and must come back without inf or warnings
    raw = _surface(100) * 1e30
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cloud = clean_points(raw)
    assert np.isfinite(cloud.points).all()
    np.testing.assert_allclose(pdist(cloud.points), pdist(raw[cloud.input_index]), rtol=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(InvalidCloudError, match=r"too large.*overflow"):
            clean_points(_surface(100) * 1e200)
        with pytest.raises(InvalidCloudError, match=r"too small.*underflow"):
            clean_points(_surface(100) * 1e-200)


def test_precision_warning_for_tiny_part_far_away():
    raw = _surface(100) * 1e-3 + 1e9
    cloud = clean_points(raw)
    assert any("large offset" in w for w in cloud.warnings)
    assert not any("large offset" in w for w in clean_points(_surface(100) + 1e6).warnings)


def test_statistical_outliers():
    base = _surface(400, 4)
    far = np.array([[5.0, 5.0, 5.0], [-4.0, 3.0, 8.0], [0.5, 0.5, 3.0]])
    raw = np.concatenate([base[:100], far, base[100:]])
    kept = clean_points(raw)
    assert kept.n_points == 403 and kept.n_outliers == 0
    cloud = clean_points(raw, remove_outliers=True)
    assert cloud.n_outliers >= 3
    assert not set(range(100, 103)) & set(cloud.input_index.tolist())
    assert cloud.n_points == 403 - cloud.n_outliers
    assert cloud.n_outliers < 20  # the sheet itself is not eaten
    assert any("outlier" in w for w in cloud.warnings)
    _check_map(cloud, raw)


def test_voxel_downsampling_keeps_real_points_nearest_the_centroid():
    raw = _surface(2000, 5) * 3 + 100.0
    h = 0.4
    cloud = clean_points(raw, voxel_size=h)
    _check_map(cloud, raw)
    assert 30 <= cloud.n_points < 2000
    assert any("voxel downsampling" in w for w in cloud.warnings)
    # brute force: same grid (origin at the centred cloud's minimum), nearest to centroid
    centred = raw - (raw.min(axis=0) + raw.max(axis=0)) / 2
    cell = np.floor((centred - centred.min(axis=0)) / h).astype(int)
    expected = []
    for key in {tuple(c) for c in cell}:
        members = np.flatnonzero((cell == key).all(axis=1))
        d = np.linalg.norm(centred[members] - centred[members].mean(axis=0), axis=1)
        expected.append(members[np.argmin(d)])
    np.testing.assert_array_equal(cloud.input_index, np.sort(expected))


def test_deterministic_bit_identical():
    rng = np.random.default_rng(8)
    base = _surface(500, 6) * 10 + 4e5
    raw = np.concatenate([base, base[rng.integers(0, 500, 100)] + 1e-15])
    raw = np.concatenate([raw, [[1e3, 1e3, 1e3]]])
    kwargs = {"remove_outliers": True, "voxel_size": 0.3}
    a = clean_points(raw, **kwargs)
    b = clean_points(raw.copy(), **kwargs)
    assert a.points.tobytes() == b.points.tobytes()
    assert a.input_index.tobytes() == b.input_index.tobytes()
    assert a.offset.tobytes() == b.offset.tobytes()
    assert (a.n_duplicates, a.n_outliers, a.warnings) == (b.n_duplicates, b.n_outliers, b.warnings)


def test_input_is_not_modified():
    raw = _surface(100) + 1e6
    before = raw.copy()
    clean_points(raw, voxel_size=0.1, min_points=5)
    np.testing.assert_array_equal(raw, before)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"dedup_tolerance": -1},
        {"dedup_tolerance": float("nan")},
        {"voxel_size": 0},
        {"outlier_neighbors": 0},
        {"outlier_std_ratio": 0},
        {"min_points": 0},
        {"max_points": 0},
    ],
)
def test_invalid_options(kwargs):
    with pytest.raises(ValueError):
        clean_points(_surface(50), **kwargs)
