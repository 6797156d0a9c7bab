"""Pose accuracy of partial matching: a single-view scan of a generated part, in a
random pose, is posed on its library cloud as the service poses its top hit
(coarse poses from the part index, registration, the search around its pose,
refinement on the analysed points) to within the issue's 2 degrees."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hks import AnalysisParams, analyze_points
from hks.feature_sets import features_of
from hks.inspection import refine_pose
from hks.normals import oriented_normals
from hks.part_index import coarse_poses, model_entry, query_entry
from hks.registration import register, search_around
from synthetic import csg
from synthetic import scanner as sc

PARAMS = AnalysisParams(n_eigenpairs=60)
#: the service's refinement gate, in spacings (service.comparisons.GATE_SPACINGS)
GATE_SPACINGS = 3.0


def _analysed(points: np.ndarray):  # type: ignore[no-untyped-def]
    res = analyze_points(points, PARAMS)
    return res, features_of(res)


@pytest.fixture(scope="module")
def bracket():
    """The L-bracket family (no symmetry: one right pose), its library cloud in a
    random pose, analysed."""
    rng = np.random.default_rng(3)
    surface = csg.sample_part(csg.part("l_bracket", 0), 40_000, seed=1, pose=False)
    T_lib = sc.random_pose(rng, scale=2.0 * sc.diagonal(surface))
    lib_pts = sc.apply(T_lib, surface[rng.permutation(surface.shape[0])[:5000]])
    return surface, T_lib, _analysed(lib_pts)


def _rotation_deg(R: np.ndarray, R_true: np.ndarray) -> float:
    c = (float(np.trace(R @ R_true.T)) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


@pytest.mark.slow
# 11, 14, 15: registered 19, 179 and 0.8 degrees off (the last 4 sample spacings
# along a face) before the search around the pose and 8 coarse poses a model;
# 15 again 179.9 degrees off with the crease operator until the best pose of each
# kind of start was flipped and refined and the search repeated from a better pose
@pytest.mark.parametrize("seed", [11, 12, 14, 15])
def test_a_single_view_is_posed_within_two_degrees(bracket, seed):
    surface, T_lib, (lib_res, lib_fs) = bracket
    rng = np.random.default_rng(seed)
    view = sc.single_view(surface, sc.random_direction(rng), rng, noise=0.002)
    view = view[rng.permutation(view.shape[0])[:2500]]
    T_scan = sc.random_pose(rng, scale=2.0 * sc.diagonal(surface))
    scan_res, scan_fs = _analysed(sc.apply(T_scan, view))
    # the truth between the analysed (centred) frames: x_lib = R x_scan + t
    T = T_lib @ np.linalg.inv(T_scan)
    R_true = T[:3, :3]
    t_true = T[:3, 3] + R_true @ scan_res.cloud.offset - lib_res.cloud.offset

    scan_pts, lib_pts = scan_res.cloud.points, lib_res.cloud.points
    starts = coarse_poses(query_entry(scan_fs, scan_pts), model_entry(lib_fs, lib_pts))
    reg = register(scan_fs, lib_fs, starts=[(c.rotation, c.translation) for c in starts])
    reg = search_around(scan_fs, lib_fs, reg)
    spacing = max(scan_fs.spacing, lib_fs.spacing)
    R, t, _ = refine_pose(
        scan_pts,
        lib_pts,
        oriented_normals(lib_pts),
        reg.rotation,
        reg.translation,
        gate=GATE_SPACINGS * spacing,
    )
    rot = _rotation_deg(R, R_true)
    centre = scan_pts.mean(axis=0)
    moved = float(np.linalg.norm((R @ centre + t) - (R_true @ centre + t_true)))
    print(f"seed {seed}: rotation {rot:.2f} deg, translation {moved / spacing:.2f} spacings")
    assert rot <= 2.0
    assert moved <= 1.0 * spacing
