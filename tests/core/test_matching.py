"""Feature sets, correspondences and partial matching."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from hks import AnalysisParams, analyze_points, shapes
from hks.matching import features_of, match_features, partial_distance

PARAMS = AnalysisParams(n_eigenpairs=60)
CORNERS = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))


@pytest.fixture(scope="module")
def library():
    clouds = {"cube": shapes.cube(3000, seed=0), "sphere": shapes.sphere(3000, seed=0),
              "cylinder": shapes.cylinder(3000, seed=0), "torus": shapes.torus(3000, seed=0),
              "box": shapes.box(3000, size=(2.0, 1.0, 1.0), seed=0)}
    out = {}
    for name, pts in clouds.items():
        res = analyze_points(pts, PARAMS)
        out[name] = (res, features_of(res))
    return out


def test_limited_view_matches_the_full_cube(library):
    p = shapes.cube(4500, seed=1)
    p = p[p[:, 0] > -0.3] @ shapes.random_rotation(1).T
    res = analyze_points(p, PARAMS)
    f = features_of(res)
    assert f.near_boundary.any()  # the cut is seen
    d = {name: partial_distance(f, full) for name, (_, full) in library.items()}
    assert min(d, key=d.__getitem__) == "cube"


def test_corners_map_to_corners_on_a_rotated_resampled_copy(library):
    res_a, fa = library["cube"]
    rot = shapes.random_rotation(4)
    res_b = analyze_points(shapes.cube(3500, seed=4) @ rot.T, PARAMS)
    fb = features_of(res_b)
    c = match_features(fa, fb)
    assert len(c) >= 4
    xa = res_a.cloud.points[c.a_index]  # centred by cleaning; the offset is ~0.01
    xb = res_b.cloud.points[c.b_index] @ rot  # back to the cube frame
    near_a = np.linalg.norm(xa[:, None] - CORNERS[None], axis=2).min(axis=1) < 0.2
    near_b = np.linalg.norm(xb[:, None] - CORNERS[None], axis=2).min(axis=1) < 0.25
    assert near_a.sum() >= 4
    assert np.all(near_b[near_a])  # every corner feature maps to a corner
    assert np.all((c.score > 0) & (c.score <= 1))
    again = match_features(fa, fb)
    np.testing.assert_array_equal(c.a_index, again.a_index)
    np.testing.assert_array_equal(c.b_index, again.b_index)
