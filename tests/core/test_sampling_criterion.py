"""The sampling criterion eps < rho/16: eps estimates, feature radii, verdicts."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hks import HKSError
from hks.sampling_criterion import SamplingReport, sampling_criterion
from synthetic import parts, scans, shapes


def test_sphere_holds_and_measures_its_radius() -> None:
    rep = sampling_criterion(shapes.sphere(8000, radius=1.0, seed=1), spacing=0.04)
    assert rep.verdict == "holds"
    assert rep.warning is None
    assert rep.fraction_failing == 0.0
    assert rep.rho_min == pytest.approx(1.0, rel=0.05)
    assert rep.spacing == 0.04
    # Poisson sampling: the 0.99 quantile of the NN distance is sqrt(ln 100 / pi) spacings
    spacing = math.sqrt(4 * math.pi / 8000)
    assert rep.eps_cover == pytest.approx(math.sqrt(math.log(100) / math.pi) * spacing, rel=0.1)


def test_eps_cover_is_the_covering_radius_of_99_percent_of_the_surface() -> None:
    pts = shapes.sphere(5000, seed=2)
    probes = shapes.sphere(200_000, seed=3)
    d, _ = cKDTree(pts).query(probes)
    rep = sampling_criterion(pts)
    assert rep.eps_cover == pytest.approx(float(np.quantile(d, 0.99)), rel=0.1)


@pytest.mark.parametrize("n", [6000, 20000])
def test_sharp_box_fails_at_sharp_features_near_the_edges(n: int) -> None:
    s = parts.rounded_box(n, fillet_radius=0.0, seed=1)
    rep = sampling_criterion(s.points)
    assert rep.verdict == "fails_at_sharp_features"
    assert rep.warning is not None and "sharp" in rep.warning
    # the estimated edge radius is at the sampling scale, whatever the density
    assert rep.rho_min < rep.neighborhood_radius
    de = s.edge_distance()
    assert np.all(de[rep.sharp] < 2 * rep.neighborhood_radius)
    assert np.median(de[rep.failing]) < rep.neighborhood_radius
    # far from the edges the faces are flat
    assert np.all(~rep.failing[de > 3 * rep.neighborhood_radius])


def test_filleted_box_resolved_radius_and_verdicts() -> None:
    s = parts.rounded_box(8000, fillet_radius=0.25, seed=1)
    rep = sampling_criterion(s.points)
    assert rep.verdict == "fails"  # resolved, but eps > 0.25 / 16
    assert rep.rho_resolved_min == pytest.approx(0.25, rel=0.15)
    fillet = s.kind != parts.FACE
    assert np.median(rep.radius[fillet]) == pytest.approx(0.25, rel=0.05)
    assert rep.n_points_needed > 8000
    assert "fails" in (rep.warning or "")
    # a large fillet, eps < 0.8 / 16 = 0.05: the criterion holds
    big = sampling_criterion(parts.rounded_box(12000, fillet_radius=0.8, seed=1).points)
    assert big.verdict == "holds"
    assert big.rho_min == pytest.approx(0.8, rel=0.1)


def test_noise_is_not_curvature_and_does_not_hide_a_fillet() -> None:
    rng = np.random.default_rng(0)
    plane = np.c_[rng.random((20000, 2)) * 2, rng.normal(scale=0.01, size=20000)]
    rep = sampling_criterion(plane)
    assert rep.fraction_failing <= 0.002
    assert rep.noise == pytest.approx(0.01, rel=0.3)
    noisy = parts.rounded_box(20000, fillet_radius=0.5, noise=0.01, seed=2)
    rep = sampling_criterion(noisy.points)
    assert rep.verdict == "fails"  # eps ~ 0.04 > 0.5 / 16
    assert 0.25 < rep.rho_min < 0.6


def test_report_is_json_ready_and_deterministic() -> None:
    pts = parts.rounded_box(3000, fillet_radius=0.0, seed=3).points
    rep = sampling_criterion(pts)
    d = rep.as_dict()
    text = json.dumps(d, allow_nan=False)
    assert json.loads(text)["verdict"] == rep.verdict
    assert set(d) >= {"spacing", "eps_cover", "rho_min", "fraction_failing", "verdict", "warning"}
    again = sampling_criterion(pts)
    assert again.as_dict() == d
    # point order and rigid motion do not change the verdict or the numbers (much)
    rot = scans.random_rotation(4)
    perm = np.random.default_rng(5).permutation(pts.shape[0])
    moved = sampling_criterion(pts[perm] @ rot.T + np.array([10.0, -3.0, 2.0]))
    assert moved.verdict == rep.verdict
    assert moved.eps_cover == pytest.approx(rep.eps_cover, rel=1e-9)
    assert moved.fraction_failing == pytest.approx(rep.fraction_failing, abs=0.01)
    assert isinstance(rep, SamplingReport)


def test_fast_at_100k_points() -> None:
    pts = parts.union_of_cubes(100_000, fillet_radius=0.1, seed=1).points
    sampling_criterion(pts[:2000])  # compile outside the timing
    # machines running this are shared: time against one 24-NN query of the cloud
    # (the criterion's own first step) rather than the clock; measured ~2-3 such
    # queries, < 1 s in all on an idle 2-core machine
    t0 = time.perf_counter()
    cKDTree(pts).query(pts, k=25, workers=-1)
    query = time.perf_counter() - t0
    t0 = time.perf_counter()
    rep = sampling_criterion(pts)
    assert time.perf_counter() - t0 < 6 * query + 0.5
    assert rep.radius.shape == (100_000,)


def test_invalid_input() -> None:
    with pytest.raises(HKSError):
        sampling_criterion(np.zeros((10, 2)))
    with pytest.raises(HKSError):
        sampling_criterion(shapes.sphere(20))
    with pytest.raises(HKSError):
        sampling_criterion(shapes.sphere(200), n_neighbors=5)


def test_large_clouds_are_judged_on_a_subset_with_the_full_clouds_eps() -> None:
    pts = parts.rounded_box(30000, fillet_radius=0.0, seed=6).points
    full = sampling_criterion(pts, max_points=None)
    sub = sampling_criterion(pts, max_points=10000)
    assert full.evaluated is None and sub.evaluated is not None
    assert sub.radius.shape == (10000,) and sub.as_dict()["n_evaluated"] == 10000
    assert sub.eps_cover == pytest.approx(full.eps_cover, rel=0.03)
    assert sub.verdict == full.verdict == "fails_at_sharp_features"
