"""Inspection numerics (hks.inspection): signed distance to meshes and to point
references, pose refinement and out-of-tolerance regions."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hks.inspection import (
    MeshSurface,
    PointSurface,
    _closest_on_triangle,
    deviation_regions,
    mesh_signed_distance,
    orient_faces,
    refine_pose,
    summarize,
)
from hks.normals import oriented_normals
from synthetic import parts
from synthetic.meshes import add_bump, bracket, sample_mesh


def _knn(points: np.ndarray, k: int = 10) -> np.ndarray:
    return cKDTree(points).query(points, k=k + 1)[1][:, 1:]


def _inside_bracket(p: np.ndarray) -> np.ndarray:
    def box(lo: list[float], hi: list[float]) -> np.ndarray:
        return np.all((p >= lo) & (p <= hi), axis=1)

    return box([0, 0, 0], [3, 2, 0.5]) | box([0, 0, 0], [1, 1, 1.5]) | box([2, 1.5, 0], [3, 2, 1])


def test_mesh_distance_is_exact_and_signed_right_everywhere() -> None:
    V, F = bracket()
    rng = np.random.default_rng(0)
    P = rng.uniform([-0.5, -0.5, -0.5], [3.5, 2.5, 2.0], (3000, 3))
    # many points right at edges and corners, where a face normal gives the wrong sign
    P[:500] = V[rng.integers(0, V.shape[0], 500)] + rng.normal(0, 0.02, (500, 3))
    d, closest = MeshSurface(V, F).signed_distance(P)
    assert np.all((d < 0) == _inside_bracket(P))
    tmp = np.empty(3)
    for i in range(0, 3000, 60):  # against brute force over every triangle
        best = np.inf
        for f in F:
            _closest_on_triangle(P[i], V[f[0]], V[f[1]], V[f[2]], tmp)
            best = min(best, float(np.sum((P[i] - tmp) ** 2)))
        assert abs(abs(d[i]) - np.sqrt(best)) < 1e-12
    assert np.allclose(np.linalg.norm(P - closest, axis=1), np.abs(d))


def test_mesh_orientation_is_repaired() -> None:
    V, F = bracket()
    flipped = F.copy()
    rng = np.random.default_rng(1)
    some = rng.random(F.shape[0]) < 0.4
    flipped[some] = flipped[some][:, ::-1]
    fixed = orient_faces(V, flipped)
    # every face comes back in the consistent outward order (a cyclic shift of it)
    for f, g in zip(fixed, F, strict=True):
        assert any(np.array_equal(np.roll(f, s), g) for s in range(3))
    inward = F[:, ::-1]
    P = rng.uniform(-0.5, 3.5, (500, 3))
    assert np.array_equal(mesh_signed_distance(P, V, inward), mesh_signed_distance(P, V, F))


def test_sphere_mesh_distance() -> None:
    V, F = parts.rounded_box_mesh(fillet_radius=1.0, edge_length=0.05)  # a cubed sphere
    rng = np.random.default_rng(2)
    Q = rng.normal(size=(2000, 3))
    Q *= rng.uniform(0.3, 1.7, (2000, 1)) / np.linalg.norm(Q, axis=1, keepdims=True)
    d = mesh_signed_distance(Q, V, F)
    assert np.abs(d - (np.linalg.norm(Q, axis=1) - 1)).max() < 2e-3  # the chords' sagitta


def test_mesh_rejects_what_is_not_a_mesh() -> None:
    from hks.errors import InvalidCloudError

    with pytest.raises(InvalidCloudError):
        MeshSurface(np.zeros((3, 3)), np.array([[0, 1, 2]]))  # no area
    with pytest.raises(InvalidCloudError):
        MeshSurface(np.eye(3), np.array([[0, 1, 3]]))


def test_point_reference_distance_follows_curved_faces() -> None:
    ref = parts.union_of_cubes(20000, fillet_radius=0.1, seed=1)
    surface = PointSurface(ref.points, oriented_normals(ref.points))
    sigma = 0.004
    scan = parts.union_of_cubes(6000, fillet_radius=0.1, seed=2, noise=sigma)
    d = surface.signed_distance(scan.points)
    true = np.einsum("ij,ij->i", scan.points - scan.surface, scan.normals)
    assert np.sqrt(np.mean((d - true) ** 2)) < 0.2 * sigma
    assert np.sqrt(np.mean(d**2)) < 1.1 * sigma
    # a plane fit would be biased on the fillets (radius 0.1): the quadric is not
    on_fillet = scan.kind != parts.FACE
    assert abs(np.mean((d - true)[on_fillet])) < 0.1 * sigma


def test_mesh_inspection_after_refinement_rms_and_bump() -> None:
    """A noisy scan of the bracket, moved off its pose, against the bracket's mesh:
    RMS within 10 % of the noise; with a bump of 1 % of the diagonal, the bump is
    the largest region out of tolerance, at the right place."""
    V, F = bracket()
    mesh = MeshSurface(V, F)
    diag = float(np.linalg.norm(np.ptp(V, axis=0)))
    sigma, h = 0.002 * diag, 0.01 * diag
    ref, ref_n = sample_mesh(V, F, 8000, seed=1)
    pts, nrm = sample_mesh(V, F, 5000, seed=2)
    rng = np.random.default_rng(3)
    noisy = pts + rng.normal(0, sigma, pts.shape)
    centre = np.array([1.75, 0.0, 0.25])  # on the plate's y = 0 face
    bumped = add_bump(noisy, nrm, centre, 0.4, h)
    # the scan arrives slightly off (as after a coarse registration)
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(3.0)
    R_off = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K
    t_off = np.array([0.03, -0.02, 0.01])
    for scan, bump in ((noisy, False), (bumped, True)):
        moved = (scan - t_off) @ R_off  # inverse of x -> R_off x + t_off
        R, t, res = refine_pose(moved, ref, ref_n, R_off, t_off, gate=0.1)
        posed = moved @ R.T + t
        d, _ = mesh.signed_distance(posed)
        s = summarize(posed, d, 0.005 * diag, _knn(posed), areas=None)
        if not bump:
            assert s.rms < 1.1 * sigma, (s.rms, sigma)
            assert res < 1.5 * sigma
        else:
            top = s.regions[0]
            assert np.linalg.norm(top.centre - centre) < 0.02 * diag, top.centre
            assert top.max_deviation > 0.8 * h and top.mean_deviation > 0
            assert all(g.area <= top.area for g in s.regions)


def test_regions_split_by_side_sorted_by_area() -> None:
    g = np.stack(np.meshgrid(np.arange(40.0), np.arange(40.0), indexing="ij"), -1).reshape(-1, 2)
    P = np.c_[g, np.zeros(len(g))]
    dev = np.zeros(len(P))
    big = np.linalg.norm(g - [10, 10], axis=1) < 5  # raised, 69 points
    small = np.linalg.norm(g - [30, 30], axis=1) < 3  # sunk, 29 points: a smaller area
    dev[big], dev[small] = 2.0, -3.0
    dev[np.linalg.norm(g - [10, 16], axis=1) < 1.01] = -2.0  # touching the big one, other side
    dev[0] = 5.0  # a single spike
    regions, isolated = deviation_regions(P, dev, 1.0, _knn(P, 8))
    assert [r.max_deviation for r in regions] == [2.0, -3.0, -2.0]
    assert regions[0].points.size == big.sum() and np.allclose(regions[0].centre, [10, 10, 0])
    assert isolated == 1
    s = summarize(P, dev, 1.0, _knn(P, 8))
    assert s.n_regions == 3 and s.within_tolerance == pytest.approx(np.mean(dev == 0))
    with pytest.raises(ValueError):
        summarize(P, dev, 0.0, _knn(P, 8))
