"""Thin walls: the operator keeps the two faces of a wall apart (issue 12).

A washer and a plate 3 sample spacings thick, 20k area-uniform points on their
exact meshes (synthetic.cad_meshes), scaled to unit area.  Reference: the
intrinsic-Delaunay cotan FEM of the same mesh refined to edges of 0.012
(converged to about 0.2 %: bench/accuracy.py prints the two-level difference).
Before the same-sheet neighbourhoods (hks.surface_graph) the plate's area came
out 0.84 and its mean error on the first 30 eigenvalues was 24 %; measured
after: washer area 1.009, first 10 eigenvalues 3.3 % mean, plate 1.011 and
3.7 %.  Targets of the issue at 20k points: area within 2 % here, mean error
<= 4 %.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable

import numpy as np
import pytest
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

pytest.importorskip("manifold3d")
pytest.importorskip("robust_laplacian")

import hks
from hks import reduced_basis, surface_graph
from hks.farthest_points import farthest_point_sample_on_graph
from hks.laplacian import DEFAULT_KERNEL_RADIUS
from hks.neighbors import local_frames, radius_graph
from hks.reduced_basis import operator_parts, partition_of_unity_basis
from hks.sampling_criterion import MIN_WALL_SPACINGS
from hks.surface_graph import surface_balls
from synthetic import cad_meshes as cm
from synthetic.scans import random_rotation
from synthetic.shapes import cube, cylinder, sphere, torus

N = 20_000
N_EIG = 10


def _part(build: Callable[[float], cm.Mesh], spacings: float, n: int) -> cm.Mesh:
    mesh, _ = cm.scaled_to_unit_area(build(cm.wall_for_spacings(build, spacings, n)))
    return mesh


def _sample(mesh: cm.Mesh, n: int, seed: int) -> np.ndarray:
    pts, _ = cm.sample_on_mesh(mesh, n, seed=seed)
    return pts @ random_rotation(seed).T


@pytest.fixture(scope="module", params=["washer", "plate"])
def thick3(request: pytest.FixtureRequest) -> tuple[str, np.ndarray, hks.AnalysisResult]:
    build = {"washer": cm.washer, "plate": cm.plate_with_holes}[request.param]
    mesh = _part(build, 3.0, N)
    ref = cm.fem_eigenvalues(cm.refine_to_length(mesh, 0.012), N_EIG)
    return request.param, ref, hks.analyze_points(_sample(mesh, N, seed=3))


@pytest.mark.slow
def test_area_of_a_wall_three_spacings_thick(
    thick3: tuple[str, np.ndarray, hks.AnalysisResult],
) -> None:
    name, _, res = thick3
    assert abs(res.diagnostics["area"] - 1.0) <= 0.02, (name, res.diagnostics["area"])


@pytest.mark.slow
def test_first_eigenvalues_of_a_wall_three_spacings_thick(
    thick3: tuple[str, np.ndarray, hks.AnalysisResult],
) -> None:
    name, ref, res = thick3
    vals = res.eigenvalues[res.eigenvalues > 1e-6 * res.eigenvalues[-1]][:N_EIG]
    rel = np.abs(vals - ref) / ref
    assert rel.mean() <= 0.04, (name, np.round(rel, 3))
    # the wall is seen, and 3 spacings is resolved: no thin-wall warning
    walls = res.diagnostics["walls"]
    assert walls["spacings"] == pytest.approx(3.0, rel=0.15), (name, walls)
    assert walls["resolved"] and walls["spacing_needed"] is None
    assert not any(w.startswith("thin walls") for w in res.diagnostics["warnings"]), name


def test_a_cloud_too_coarse_for_its_wall_says_so_with_numbers() -> None:
    n = 12_000
    mesh = _part(cm.washer, 0.9, n)  # 0.9 spacings at 12k points
    true_wall = cm.wall_thickness(mesh)
    assert true_wall == pytest.approx(0.9 / math.sqrt(n), rel=0.1)
    res = hks.analyze_points(_sample(mesh, n, seed=5))
    op = res.operator
    assert op is not None
    assert op.wall_thickness == pytest.approx(true_wall, rel=0.35)
    walls = res.diagnostics["walls"]
    assert walls["thickness"] == pytest.approx(op.wall_thickness)
    assert walls["spacings"] == pytest.approx(op.wall_thickness / op.spacing)
    assert walls["spacings"] < MIN_WALL_SPACINGS and not walls["resolved"]
    assert walls["spacing_needed"] == pytest.approx(op.wall_thickness / MIN_WALL_SPACINGS)
    assert walls["n_points_needed"] > n * (MIN_WALL_SPACINGS / walls["spacings"]) ** 2 - 1
    # the warning, among the result's warnings, carries the numbers
    (warning,) = [w for w in res.diagnostics["warnings"] if w.startswith("thin walls")]
    assert walls["warning"] == warning
    assert f"{op.wall_thickness:.3g}" in warning  # the thickness found
    assert f"{walls['spacing_needed']:.3g}" in warning  # the spacing needed
    assert f"{op.spacing:.3g}" in warning  # the spacing now
    # JSON-ready: the worker stores the diagnostics as they are (service metadata)
    assert json.loads(json.dumps(walls, allow_nan=False)) == walls


def test_a_thick_part_gets_no_thin_wall_diagnostic() -> None:
    mesh, _ = cm.scaled_to_unit_area(cm.filleted_box(0.08))
    op = hks.estimate_operator(_sample(mesh, 8_000, seed=2))
    assert not any(w.startswith("thin walls") for w in op.warnings)
    assert math.isinf(op.wall_thickness) and op.thin_wall_fraction == 0.0


@pytest.mark.parametrize(
    "name",
    ["sphere", "torus", "cylinder", "cube", "noisy cube 0", "noisy cube 1", "noisy cube 3"],
)
def test_no_wall_is_found_on_smooth_creased_or_noisy_clouds(name: str) -> None:
    """Where there is no wall the surface tests do not run and change nothing.

    The noisy cubes (noise 0.4 spacings, the corner tests' clouds) put up to
    336 points on "walls" before the detection asked the other face to stand
    clear of the noise, and 3-5 (seeds 0 and 3) with too little clearance.
    """
    if name.startswith("noisy cube"):
        seed = int(name[-1])
        rng = np.random.default_rng(seed)
        pts = cube(10_000, edge=2.0, seed=seed) + rng.normal(0.0, 0.02, (10_000, 3))
    else:
        clean = {
            "sphere": lambda: sphere(4000, seed=1),
            "torus": lambda: torus(3000, seed=0),
            "cylinder": lambda: cylinder(8000),
            "cube": lambda: cube(3000),
        }
        pts = clean[name]()
    frames = local_frames(pts, 24)
    sheets = surface_graph.same_sheet(pts, frames)
    assert not sheets.seen.any() and not sheets.walled.any() and sheets.graph is None
    assert sheets.valid.all()
    assert sheets.frames is frames  # the plain kNN frames, untouched
    # nor at the kernel's reach: the kernel keeps all its pairs (noisy cube of
    # seed 1: one point with two pairs across when the noise was measured on
    # 8-neighbour planes, before asking partners alike)
    op = hks.estimate_operator(pts)
    d2 = radius_graph(pts, DEFAULT_KERNEL_RADIUS["moment"] * math.sqrt(2.0 * op.t))
    assert surface_graph.walls_at_reach(pts, sheets, d2) is sheets
    # and the reduced basis keeps its straight-line centres and supports
    assert op.sheet_graph is None


def test_a_wall_beyond_the_knn_patch_is_found_at_the_kernels_reach() -> None:
    """Ribs 3.7 spacings thick: no other face among the 24 nearest, but inside the kernel.

    Measured (20k points): the kNN test finds no point, the kernel's pairs
    2593; the ribbed plate's mean error on 30 eigenvalues 27.1 % -> 15.4 %,
    the sheet bracket's (3.6 spacings) 29.8 % -> 5.5 % (bench/accuracy.py).
    The report gives that wall too (before it said none was found).
    """
    mesh, _ = cm.scaled_to_unit_area(cm.ribbed_plate())
    pts = _sample(mesh, N, seed=1)
    frames = local_frames(pts, 24)
    sheets = surface_graph.same_sheet(pts, frames)
    assert not sheets.seen.any()
    op = hks.estimate_operator(pts)
    # the wall the kernel is kept off is reported, thickness and share of points
    true_wall = cm.wall_thickness(mesh) / op.spacing
    assert op.wall_thickness / op.spacing == pytest.approx(true_wall, rel=0.15)  # 3.90 / 3.71
    assert 0.05 < op.thin_wall_fraction < 0.3  # measured 0.136
    assert not any(w.startswith("thin walls") for w in op.warnings)  # 3.7 spacings: resolved
    d2 = radius_graph(pts, DEFAULT_KERNEL_RADIUS["moment"] * math.sqrt(2.0 * op.t))
    reach = surface_graph.walls_at_reach(pts, sheets, d2)
    assert 0.05 * N < reach.seen.sum() < 0.3 * N
    kept = surface_graph.restrict_to_sheet(d2, reach, pts)
    # a few pairs go (measured 13684 of 1012718), and those that go run across
    # a rib: mostly along the normal (a crease's pairs would run along a face)
    assert 0 < d2.nnz - kept.nnz < 0.05 * d2.nnz
    n = pts.shape[0]
    rows = np.repeat(np.arange(n), np.diff(d2.indptr))
    kept_rows = np.repeat(np.arange(n), np.diff(kept.indptr))
    cut = ~np.isin(rows * n + d2.indices, kept_rows * n + kept.indices)
    d = pts[d2.indices[cut]] - pts[rows[cut]]
    along = np.abs(np.einsum("ij,ij->i", d, reach.frames.normals[rows[cut]]))
    assert np.mean(along > 0.5 * np.linalg.norm(d, axis=1)) > 0.9  # measured 0.96


@pytest.mark.parametrize("seed", [1, 2])
def test_a_wall_beyond_the_knn_patch_keeps_its_area_in_the_grown_stars(seed: int) -> None:
    """A plate 3.6 spacings thick (8k points): the grown stars keep off its other face.

    About 1 in 10 local Delaunay stars reaches beyond the 24 nearest and is
    redone on 96 or 192 neighbours (5.5 / 8 spacings across), which hold the
    other face of a wall too thick for the kNN patch; projected into the
    plane its points cut the star.  Measured: plate area 0.969 / 0.978
    (seeds 1, 2) before dropping that layer, 0.996 / 1.000 after; the sheet
    bracket of bench/accuracy.py (3.6 spacings, 20k points) 0.950 -> 1.000.
    """
    n = 8_000
    mesh = _part(cm.plate_with_holes, 3.6, n)
    op = hks.estimate_operator(_sample(mesh, n, seed=seed))
    assert abs(op.total_area - 1.0) <= 0.01, op.total_area


@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize(
    ("build", "spacings"), [(cm.pipe, 5.0), (cm.plate_with_holes, 4.5)], ids=["pipe", "plate"]
)
def test_a_wall_a_grown_patch_barely_reaches_keeps_its_area(
    build: Callable[[float], cm.Mesh], spacings: float, seed: int
) -> None:
    """Walls 4.5-5 spacings thick (8k points): a cap of the other face in a grown star.

    The grown patch (96 neighbours, 5.5 spacings across) holds only the
    part of the other face right under the centre, often fewer points
    than half a kNN patch, which the layer test asked of a sheet; those
    points projected into the star and cut it.  Measured (seeds 1, 2):
    pipe 5 spacings 0.945 / 0.942 before, 0.998 / 0.997 after; plate with
    holes 4.5 spacings 0.977 / 0.974 before, 0.992 / 0.993 after.
    """
    n = 8_000
    mesh = _part(build, spacings, n)
    op = hks.estimate_operator(_sample(mesh, n, seed=seed))
    assert abs(op.total_area - 1.0) <= 0.01, op.total_area


def _corrugated_sheet_and_a_wall(n: int, seed: int) -> tuple[np.ndarray, float, int]:
    """A sheet folded 16 times by 45 degrees, and apart from it a wall 2.5 spacings thick.

    The wall: two parallel squares 0.5 x 0.5.  Returns the points (the
    folded sheet's first), the sample spacing and the folded sheet's count.
    """
    rng = np.random.default_rng(seed)
    slope = math.tan(math.radians(22.5))
    folded, squares = math.hypot(1.0, slope), 2 * 0.25
    eps = math.sqrt((folded + squares) / n)
    n_folded = round(n * folded / (folded + squares))
    n_square = (n - n_folded) // 2
    uv = rng.random((n_folded, 2))
    height = np.abs((8 * uv[:, 0]) % 2 - 1) / 8 * slope
    parts = [np.column_stack([uv, height])]
    for z in (0.0, 2.5 * eps):
        parts.append(np.column_stack([2 + 0.5 * rng.random((n_square, 2)), np.full(n_square, z)]))
    return np.vstack(parts), eps, n_folded


def test_crease_pairs_where_no_wall_was_found_are_not_reported_as_a_wall() -> None:
    """Creases fake pairs across; only the walls the detection found are reported.

    Next to the folds the 24-neighbour normals of both ends tilt alike and
    put a neighbour on the same face off the plane (abc4.stl, a plate with no
    two parallel faces close together, 20k points: a "wall" of 1.3 spacings
    seen by 1.2 % of the points).  Here (10k points, measured): counted on
    every point the pairs give 1.87 spacings, under the 2 that warn; counted
    where the detection found the wall, 2.49.
    """
    pts, eps, n_folded = _corrugated_sheet_and_a_wall(10_000, seed=0)
    sheets = surface_graph.same_sheet(pts, local_frames(pts, 24))
    assert not sheets.seen[:n_folded].any() and sheets.seen[n_folded:].any()
    faked, _ = surface_graph.wall_thickness(pts, sheets, among_seen=False)
    assert faked < MIN_WALL_SPACINGS * eps  # what the report said before
    op = hks.estimate_operator(pts)
    assert op.wall_thickness / op.spacing == pytest.approx(2.5, rel=0.1)
    assert not any(w.startswith("thin walls") for w in op.warnings)


def _two_sheets(gap: float) -> tuple[np.ndarray, np.ndarray, sparse.csr_matrix]:
    """Two parallel 30 x 20 grids ``gap`` apart, joined along one short side only.

    The graph is what :func:`hks.surface_graph.sheet_graph` gives a wall: edges
    along each sheet (8 grid neighbours) and around the rim, none across.
    """
    u, v = np.meshgrid(np.arange(30.0), np.arange(20.0), indexing="ij")
    grid = np.column_stack([u.ravel(), v.ravel()])
    pts = np.vstack(
        [np.column_stack([grid, np.zeros(600)]), np.column_stack([grid, np.full(600, gap)])]
    )
    sheet = np.repeat([0, 1], 600)
    pairs = cKDTree(pts).query_pairs(1.5, output_type="ndarray")
    same = sheet[pairs[:, 0]] == sheet[pairs[:, 1]]
    rim = (pts[pairs[:, 0], 0] == 0) & (pts[pairs[:, 1], 0] == 0)
    i, j = pairs[same | rim].T
    w = np.linalg.norm(pts[i] - pts[j], axis=1)
    g = sparse.csr_matrix((np.r_[w, w], (np.r_[i, j], np.r_[j, i])), shape=(1200, 1200))
    return pts, sheet, g


def test_farthest_points_along_the_surface_sample_each_face_of_a_wall() -> None:
    """A wall thinner than the sample spacing: each face gets its share along the graph.

    In straight lines the two faces (0.5 apart, samples about 7 apart) are one
    sheet, and which face a sample lands on is chance: measured 15 / 9 samples
    and a point 9.5 from the nearest sample on its own face, against 13 / 11
    and 8.6 along the graph (the grid and both samplings are deterministic).
    """
    pts, sheet, g = _two_sheets(0.5)
    picked = farthest_point_sample_on_graph(pts, g, 24)
    assert len(set(picked.tolist())) == 24
    per_face = np.bincount(sheet[picked], minlength=2)
    assert per_face.min() >= 11, per_face
    # every point has a sample on its own face within the sample spacing or so
    same = sheet[:, None] == sheet[picked][None, :]
    d = np.linalg.norm(pts[:, None, :] - pts[picked][None, :, :], axis=2)
    assert np.where(same, d, np.inf).min(axis=1).max() < 9.0
    # deterministic, and a component too small for a sample gets none
    assert np.array_equal(picked, farthest_point_sample_on_graph(pts, g, 24))
    g2 = g.tolil()
    g2[:, 1199] = 0
    g2[1199, :] = 0
    lone = farthest_point_sample_on_graph(pts, g2.tocsr(), 24, min_component=2)
    assert 1199 not in lone


def test_surface_balls_keep_to_the_face_of_the_wall() -> None:
    pts, sheet, g = _two_sheets(0.5)
    centre = 15 * 20 + 10  # mid-sheet on face 0, far from the rim
    indptr, idx, dist = surface_balls(g, pts, np.array([centre]), 4.0)
    assert indptr[-1] == idx.size == dist.size
    assert set(sheet[idx].tolist()) == {0}  # the other face, 0.5 away, is not in it
    near = np.flatnonzero((np.linalg.norm(pts - pts[centre], axis=1) < 4.0) & (sheet == 0))
    assert set(idx.tolist()) == set(near.tolist())  # the own face within the radius is
    assert np.allclose(dist, np.linalg.norm(pts[idx] - pts[centre], axis=1))
    # at the rim both faces are near along the surface too
    rim = 10  # (0, 10) on face 0
    _, idx_rim, _ = surface_balls(g, pts, np.array([rim]), 4.0)
    assert set(sheet[idx_rim].tolist()) == {0, 1}


@pytest.mark.slow
def test_the_reduced_basis_follows_the_faces_of_a_wall() -> None:
    """Tray 3 spacings thick, 8k points, 400 centres (4.5 sample spacings apart).

    In straight-line supports each basis function spans both faces: measured
    4.3 % mean / 23.7 % max from the exact solve of the same operator on the
    first 20 eigenvalues (the third 56.2 against 45.4), with supports along
    the surface graph 0.5 % / 1.3 % on the first 10.  At 20k points
    (bench/accuracy.py) the tray's mean error on 30 eigenvalues went from
    15.4 % to 6.8 % (the exact solve: 6.5 %).
    """
    n, k = 8000, 40
    mesh = _part(cm.tray, 3.0, n)
    op = hks.estimate_operator(_sample(mesh, n, seed=4))
    assert op.sheet_graph is not None

    def first(vals: np.ndarray) -> np.ndarray:
        v = np.sort(vals)
        return v[v > 1e-6 * v[-1]][:10]

    exact = first(hks.laplacian_spectrum(op, basis=None, n_eigenpairs=k).eigenvalues)
    auto = hks.laplacian_spectrum(op, n_eigenpairs=k)
    assert (
        auto.diagnostics.solver.startswith("reduced[") and "lobpcg" not in auto.diagnostics.solver
    )
    along = first(auto.eigenvalues)
    straight = first(
        hks.laplacian_spectrum(
            op.L,
            op.M,
            basis=partition_of_unity_basis(op.points, op.areas, n_centres=10 * k),
            n_eigenpairs=k,
        ).eigenvalues
    )
    assert np.max(np.abs(along - exact) / exact) <= 0.03, np.round(along / exact - 1, 3)
    assert np.max(np.abs(straight - exact) / exact) > 0.1  # what it fixes (measured 0.24)


@pytest.mark.slow
def test_supports_wider_than_a_wall_the_operator_does_not_see_follow_the_surface() -> None:
    """Plate 4.5 spacings thick, 20k points, 200 centres (14 sample spacings).

    No pair of the operator's kernel crosses the wall (no surface graph), but
    each straight-line support holds both faces.  Measured against the exact
    solve of the same operator on the first 30 eigenvalues: 5.2 % mean /
    17.0 % max in straight lines, 1.7 % / 4.0 % along the coupling graph
    (bench/accuracy.py at 100k points, 1000 centres: 14.3 % -> 1.3 %).
    """
    n, k, centres = 20_000, 40, 200
    op = hks.estimate_operator(_sample(_part(cm.plate_with_holes, 4.5, n), n, seed=4))
    assert op.sheet_graph is None

    def first(vals: np.ndarray) -> np.ndarray:
        v = np.sort(vals)
        return v[v > 1e-6 * v[-1]][:30]

    exact = first(hks.laplacian_spectrum(op, basis=None, n_eigenpairs=k).eigenvalues)
    auto = first(hks.laplacian_spectrum(op, n_eigenpairs=k, n_centres=centres).eigenvalues)
    straight = first(
        hks.laplacian_spectrum(
            op.L,
            op.M,
            basis=partition_of_unity_basis(op.points, op.areas, n_centres=centres),
            n_eigenpairs=k,
        ).eigenvalues
    )
    err = np.abs(auto - exact) / exact
    assert err.mean() <= 0.025 and err.max() <= 0.06, np.round(auto / exact - 1, 3)
    assert np.max(np.abs(straight - exact) / exact) > 0.1  # what it fixes (measured 0.17)


def test_a_smooth_sheet_keeps_the_straight_line_basis() -> None:
    """No probe of the sphere's supports straddles: its basis is the straight-line one."""
    pts = sphere(20_000, seed=3)
    op = hks.estimate_operator(pts)
    m = 1000
    rho = 1.5 * math.sqrt(float(op.areas.sum()) / m)
    assert rho > reduced_basis.STRADDLE_MIN_SPACINGS * op.spacing  # the probes run
    graph = reduced_basis.coupling_graph(op.points, op.L)
    assert reduced_basis.straddling_fraction(op.points, graph, rho) == 0.0
    U = reduced_basis.operator_basis(op.points, op.areas, op.L, None, n_centres=m, support=1.5)
    V = partition_of_unity_basis(op.points, op.areas, n_centres=m, support=1.5)
    assert (U != V).nnz == 0


@pytest.mark.slow
def test_the_two_shells_of_a_hollow_box_stay_apart() -> None:
    """A closed box 3 spacings thick: two shells, two zero eigenvalues.

    At the box's edges and corners the 24-neighbour patch holds two faces of
    the crease and the other shell: no plane, so the layer tests cannot
    judge a sector neighbour straight across the wall, and the graph edge
    carries the kernel's pairs between the shells.  Measured at 8k points
    on main before the bridge test (surface_graph._without_bridges_across):
    4 graph edges and 454 pairs of L (0.038 % of its off-diagonal weight)
    between the shells, and a spurious second eigenvalue (4.67 reduced,
    2.99 exact) where the mesh has its second zero; after: none, none, and
    two zeros (at 20k points, bench/accuracy.py: 6 edges, 902 pairs, mean
    error 8.47 % -> 0.94 %).
    """
    n = 8000
    mesh = _part(cm.hollow_box, 3.0, n)
    rng = np.random.default_rng(5)  # the triangles sample_on_mesh draws
    area = mesh.triangle_areas
    tri = rng.choice(area.size, size=n, p=area / area.sum())
    nf = mesh.faces.shape[0]
    incidence = sparse.csr_matrix(
        (np.ones(3 * nf), (np.repeat(np.arange(nf), 3), mesh.faces.ravel()))
    )
    n_shells, label = connected_components(incidence @ incidence.T, directed=False)
    assert n_shells == 2
    shell = label[tri]
    op = hks.estimate_operator(_sample(mesh, n, seed=5))
    assert op.sheet_graph is not None
    g = sparse.coo_matrix(op.sheet_graph)
    assert np.sum(shell[g.row] != shell[g.col]) == 0
    L = sparse.coo_matrix(op.L)
    across = (L.row != L.col) & (shell[L.row] != shell[L.col])
    assert np.abs(L.data[across]).sum() == 0.0
    # two components, two zero eigenvalues; then the mesh's first ones
    vals = np.sort(hks.laplacian_spectrum(op, n_eigenpairs=20).eigenvalues)
    assert np.all(np.abs(vals[:2]) <= 1e-6 * vals[-1]), vals[:3]
    ref = cm.fem_eigenvalues(cm.refine_to_length(mesh, 0.02), 3)
    rel = np.abs(vals[2:5] - ref) / ref
    assert rel.mean() <= 0.04, np.round(rel, 3)  # measured 0.08 %, 1.0 %, 0.7 %


@pytest.mark.slow
def test_the_reduced_basis_keeps_the_shells_of_a_hollow_box_apart() -> None:
    """A wall 5.5 spacings thick: beyond the kernel, so no wall and no surface graph.

    The operator is two parts (nothing couples the shells), but straight-line
    farthest points 6.3 spacings apart (200 centres at 8k points) put few
    centres on the inner shell and supports over both: measured on main, a
    second eigenvalue of 6.54 where the exact solve of the same operator
    has 0 (the bench's hollow box at 100k points, 6.7 spacings: 23.6 % mean
    error).  Each part now gets its own basis (reduced_basis.operator_parts).
    """
    n = 8000
    mesh = _part(cm.hollow_box, 5.5, n)
    op = hks.estimate_operator(_sample(mesh, n, seed=5))
    assert op.sheet_graph is None
    parts = operator_parts(op.L)
    assert parts is not None and np.bincount(parts).size == 2
    vals = np.sort(hks.laplacian_spectrum(op, n_eigenpairs=20, n_centres=200).eigenvalues)
    assert np.all(np.abs(vals[:2]) <= 1e-6 * vals[-1]), vals[:3]
    ref = cm.fem_eigenvalues(cm.refine_to_length(mesh, 0.02), 3)
    rel = np.abs(vals[2:5] - ref) / ref
    assert rel.mean() <= 0.04, np.round(rel, 3)  # measured 1.4 %, 2.2 %, 1.2 %


def test_two_separate_parts_give_two_zero_eigenvalues() -> None:
    """A user's cloud may hold two parts: nothing joins them, so 0 twice."""
    a = sphere(3000, seed=1)
    b = 0.7 * sphere(3000, seed=2) + np.array([4.0, 0.0, 0.0])
    res = hks.analyze_points(np.vstack([a, b]))
    vals = np.sort(res.eigenvalues)
    assert np.all(np.abs(vals[:2]) <= 1e-6 * vals[-1]), vals[:3]
    assert vals[2] > 1e-3 * vals[-1], vals[:3]


@pytest.mark.slow
def test_a_washer_two_spacings_thick_keeps_its_faces_apart() -> None:
    """A washer 2 spacings thick: the 24-neighbour patch is a slab of both faces.

    There the PCA normal has no plane to find, and next to the rim the
    two-sided tests of ``surface_graph`` let pairs straight across the wall
    through (one end's normal leans), so the Gaussian coupled the faces and
    the modes that differ between them came out high.  Now a row that holds
    the other face as a second layer of its patch takes the plane of its own
    layer and cuts the other layer off (stars, kernel), and the basis has a
    function of the offset on supports that wrap around the rim
    (docs/accuracy.md, "Walls of 2 spacings").  Measured at 8k points, seed
    3 (seed 5): L weight between the two flat faces 7.3 % of the
    off-diagonal before, 3.2 % (3.2 %) after; mean error on the first 30
    eigenvalues 11.4 % before, 4.75 % (4.02 %) after; first 10: 4.36 %
    before, 1.51 % (1.34 %) after.
    """
    n = 8000
    mesh = _part(cm.washer, 2.0, n)
    ref = cm.fem_eigenvalues(cm.refine_to_length(mesh, 0.012), 30)
    pts, normals = cm.sample_on_mesh(mesh, n, seed=3)
    face = np.where(normals[:, 2] > 0.9, 0, np.where(normals[:, 2] < -0.9, 1, 2))
    res = hks.analyze_points(pts @ random_rotation(3).T)
    vals = res.eigenvalues[res.eigenvalues > 1e-6 * res.eigenvalues[-1]][:30]
    rel = np.abs(vals - ref) / ref
    assert rel[:10].mean() <= 0.02, np.round(rel[:10], 3)
    assert rel.mean() <= 0.06, np.round(rel, 3)
    op = hks.estimate_operator(pts @ random_rotation(3).T)
    L = sparse.coo_matrix(op.L)
    off = L.row != L.col
    across = off & (face[L.row] != face[L.col]) & (face[L.row] < 2) & (face[L.col] < 2)
    assert np.abs(L.data[across]).sum() <= 0.045 * np.abs(L.data[off]).sum()


@pytest.mark.slow
def test_a_washer_two_spacings_thick_has_no_graph_edge_across_away_from_the_rims() -> None:
    """Away from the rims the surface graph keeps to each face of a 2-spacing wall.

    A row whose patch has no clear plane tries the normals of its patch as
    planes through the point (``surface_graph._layer_planes``); a plane tilted
    through both layers could hold as many neighbours as the own layer and
    win, the row kept its bad frame, and graph edges straight across the
    wall (2 spacings long) joined the faces in the middle of the washer,
    where the kernel's surface test then let pairs across through.  Now,
    where the plane with most inliers shows no layer, the candidates that
    show the other face as a parallel layer filling the patch, with nothing
    off the plane on its other side, compete.  Measured at 8k points, seed
    3, main before: 14 graph edges between the flat faces with both ends
    more than 4 spacings from a rim, L weight across there 0.090 % of the
    off-diagonal, mean error on the first 30 eigenvalues 4.40 %; after: 2
    edges, 0.022 %, 3.52 %.  (Washer at 20k points, bench/accuracy.py:
    5.59 -> 2.43 %.)
    """
    n, seed = 8000, 3
    mesh = _part(cm.washer, 2.0, n)
    ref = cm.fem_eigenvalues(cm.refine_to_length(mesh, 0.012), 30)
    pts, normals = cm.sample_on_mesh(mesh, n, seed=seed)
    face = np.where(normals[:, 2] > 0.9, 0, np.where(normals[:, 2] < -0.9, 1, 2))
    flat = face < 2
    from_rim = np.zeros(n)
    from_rim[flat] = cKDTree(pts[~flat]).query(pts[flat])[0] * math.sqrt(n)
    op = hks.estimate_operator(pts @ random_rotation(seed).T)
    assert op.sheet_graph is not None
    g = sparse.triu(op.sheet_graph).tocoo()
    across = flat[g.row] & flat[g.col] & (face[g.row] != face[g.col])
    far = across & (np.minimum(from_rim[g.row], from_rim[g.col]) > 4.0)
    assert far.sum() <= 4, (int(far.sum()), int(across.sum()))
    L = sparse.coo_matrix(op.L)
    off = L.row != L.col
    pairs = off & flat[L.row] & flat[L.col] & (face[L.row] != face[L.col])
    pairs &= np.minimum(from_rim[L.row], from_rim[L.col]) > 4.0
    assert np.abs(L.data[pairs]).sum() <= 0.00045 * np.abs(L.data[off]).sum()
    vals = hks.laplacian_spectrum(op, n_eigenpairs=100).eigenvalues
    rel = np.abs(vals[vals > 1e-6 * vals[-1]][:30] - ref) / ref
    assert rel.mean() <= 0.04, np.round(rel, 3)
