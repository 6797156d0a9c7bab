"""ToMATo segmentation: labels cover every point, thresholds behave, the cube's 8 corners."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import sparse

from hks import AnalysisParams, analyze_points
from hks.errors import HKSError
from hks.persistence import symmetric_graph
from hks.segmentation import segment
from synthetic import shapes


def path_graph(n: int) -> sparse.csr_matrix:
    i = np.arange(n - 1)
    return symmetric_graph(sparse.coo_matrix((np.ones(n - 1), (i, i + 1)), shape=(n, n)))


def test_two_bumps_on_a_path():
    x = np.linspace(0, 1, 101)
    v = np.exp(-(((x - 0.25) / 0.08) ** 2)) + 0.8 * np.exp(-(((x - 0.75) / 0.08) ** 2))
    seg = segment(v, path_graph(101))
    assert seg.n_segments == 2
    assert [s.seed_point for s in seg.segments] == [25, 75]
    assert seg.segments[0].persistence == np.inf
    assert np.all(seg.labels[:40] == 0) and np.all(seg.labels[60:] == 1)
    one = segment(v, path_graph(101), threshold=0.9)
    assert one.n_segments == 1 and np.all(one.labels == 0)


@pytest.fixture(scope="module")
def cube_result():
    rng = np.random.default_rng(3)
    pts = shapes.cube(3000, seed=3) + rng.normal(0.0, 0.01, (3000, 3))
    return analyze_points(pts, AnalysisParams(n_eigenpairs=30))


def test_labels_cover_every_point(cube_result):
    res = cube_result
    v = res.signature[:, res.signature.shape[1] * 3 // 4]
    seg = segment(v, res.neighbors, smoothing_steps=1, mass=res.mass)
    n = v.shape[0]
    assert seg.labels.shape == (n,)
    assert seg.labels.min() == 0 and seg.labels.max() == seg.n_segments - 1
    assert sum(s.size for s in seg.segments) == n
    np.testing.assert_allclose(sum(s.area for s in seg.segments), res.mass.sum())
    for s in seg.segments:
        assert seg.labels[s.seed_point] == s.label
        assert s.persistence >= seg.threshold
    # 8 corner basins, each seeded near a different corner
    assert seg.n_segments == 8
    seeds = res.cloud.points[[s.seed_point for s in seg.segments]]
    assert np.all(np.abs(np.abs(seeds) - 1.0).max(axis=1) < 0.15)
    # deterministic
    again = segment(v, res.neighbors, smoothing_steps=1, mass=res.mass)
    np.testing.assert_array_equal(seg.labels, again.labels)


def test_threshold_monotone_and_n_segments(cube_result):
    res = cube_result
    v = res.signature[:, 10]
    counts = [
        segment(v, res.neighbors, threshold=t, relative=True).n_segments
        for t in (0.001, 0.01, 0.1, 0.5)
    ]
    assert counts == sorted(counts, reverse=True)
    assert segment(v, res.neighbors, n_segments=3).n_segments == 3
    with pytest.raises(HKSError):
        segment(v, res.neighbors, threshold=1.0, n_segments=2)
