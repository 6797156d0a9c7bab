"""The whole analysis of one cloud: points -> Laplacian -> spectrum -> HKS.

This is what the worker runs, and what a notebook user calls to get everything
the service would store.  ``progress(stage, fraction)`` is called at each stage
boundary; stages are, in order, ``STAGES``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from scipy import sparse

from .cleaning import PointCloud, clean_points, representatives, robust_spacing
from .determinism import deterministic_blas
from .errors import HKSError, SolverError
from .fragments import (
    MIN_COMPONENT_FRACTION,
    MIN_COMPONENT_POINTS,
    MIN_PART_FRACTION,
    MIN_PART_POINTS,
    ComponentRule,
    KeepParts,
    PartSplit,
    component_rule,
    split_parts,
)
from .laplacian import (
    DEFAULT_AREA_NEIGHBORS,
    DEFAULT_T_FACTOR,
    LaplacianOperator,
    Method,
    Normalization,
    TimeRule,
    estimate_operator,
)
from .mesh import DEFAULT_MESH_VERTICES, TriangleMesh, clean_mesh, refine_mesh, target_edge_length
from .neighbors import local_frames
from .reduced_basis import (
    CENTRES_PER_EIGENPAIR,
    operator_basis,
    reduced_basis_centres,
    reduced_basis_support,
)
from .sampling_criterion import WallReport, sampling_criterion
from .scanprep import (
    CANONICAL_UNIT,
    Units,
    find_support_plane,
    isolated_points,
    to_canonical_units,
)
from .signature import default_times, heat_kernel_signature
from .spectrum import laplacian_spectrum

STAGES = ("reading", "cleaning", "laplacian", "eigensolve", "signature", "features", "storing")
# fraction of the job's time each stage typically takes (measured at 20k points),
# so that progress moves roughly linearly in time
_STAGE_START = {
    "reading": 0.0,
    "cleaning": 0.03,
    "laplacian": 0.06,
    "eigensolve": 0.25,
    "signature": 0.85,
    "features": 0.9,
    "storing": 0.95,
}

Progress = Callable[[str, float], None]


@dataclass(frozen=True)
class AnalysisParams:
    """Tunables of the pipeline; every field has a default that works untuned."""

    method: Method = "spcl"
    n_eigenpairs: int = 100
    n_scales: int = 100
    times: tuple[float, ...] | None = None
    n_neighbors: int = DEFAULT_AREA_NEIGHBORS
    t: float | None = None
    t_factor: float = DEFAULT_T_FACTOR
    t_rule: TimeRule | None = None
    kernel_radius: float | None = None
    normalization: Normalization | None = None
    eigensolver: str = "auto"
    n_centres: int | None = None
    hks_normalize: str | None = None
    seed: int = 0
    dedup_tolerance: float = 1e-6
    remove_outliers: bool = False
    voxel_size: float | None = None
    max_points: int | None = None
    # scans in pieces (hks.fragments): components below max(points, fraction * n) dropped
    min_component_points: int = MIN_COMPONENT_POINTS
    min_component_fraction: float = MIN_COMPONENT_FRACTION
    keep_parts: KeepParts = "all"
    # keep_parts="separate": components of at least max(points, fraction * n) are parts
    min_part_points: int = MIN_PART_POINTS
    min_part_fraction: float = MIN_PART_FRACTION
    # scan preparation (hks.scanprep)
    remove_support_plane: bool = False
    units: Units | None = None
    # a mesh is refined until about this many vertices (its longest edge below
    # hks.mesh.target_edge_length); None analyses its own vertices only
    mesh_vertices: int | None = DEFAULT_MESH_VERTICES

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if d["times"] is not None:
            d["times"] = list(d["times"])
        return d


@dataclass
class AnalysisResult:
    """Everything the analysis produced.

    Attributes
    ----------
    cloud : PointCloud
        Cleaned, centred points and their input indices.
    eigenvalues : ndarray of shape (k,)
    eigenvectors : ndarray of shape (n, k)
    mass : ndarray of shape (n,)
    times : ndarray of shape (n_times,)
    signature : ndarray of shape (n, n_times)
    neighbors : ndarray of shape (n, k_nn)
        The kNN graph that one-ring maxima are taken over.
    maxima : ndarray of shape (m,)
        One-ring maxima at the middle scale, by decreasing value.
    diagnostics : dict
        JSON-ready: spacing, t, area, components, residuals, warnings, timings.
    operator : LaplacianOperator
        The Laplacian itself (small-time heat diffusion for local features needs it).
    input_map : ndarray of shape (n_input,), optional
        For every input point, the analysed point that represents it (itself, or
        the nearest kept point when it was dropped as a duplicate or thinned by
        ``voxel_size``): ``signature[input_map]`` is a signature per input point.
    faces : ndarray of shape (f, 3), optional
        For a mesh input, its (refined) triangles over ``cloud.points``.
    """

    cloud: PointCloud
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    mass: np.ndarray
    times: np.ndarray
    signature: np.ndarray
    neighbors: np.ndarray
    diagnostics: dict[str, Any] = field(default_factory=dict)
    operator: LaplacianOperator | None = None
    input_map: np.ndarray | None = None
    #: a mesh input's triangles over ``cloud.points`` (its refined vertices), else None
    faces: np.ndarray | None = None


def use_reduced_basis(n_points: int, params: AnalysisParams) -> bool:
    """Whether the pipeline solves in the reduced basis."""
    return _basis_centres(n_points, params) is not None


def _basis_centres(n_points: int, params: AnalysisParams, *, walled: bool = False) -> int | None:
    """Centres of the reduced basis (``eigensolver``: auto, exact or reduced), or None.

    ``walled``: the operator found a wall (more centres on a large cloud,
    :func:`hks.reduced_basis.reduced_basis_centres`)."""
    if params.eigensolver == "exact":
        return None
    if params.eigensolver == "reduced":
        return params.n_centres or CENTRES_PER_EIGENPAIR * params.n_eigenpairs
    if params.eigensolver != "auto":
        raise HKSError(f"unknown eigensolver {params.eigensolver!r}; use auto, exact or reduced")
    return reduced_basis_centres(n_points, params.n_eigenpairs, params.n_centres, walled=walled)


def _noop(stage: str, fraction: float) -> None:
    return None


def analyze_cloud(
    cloud: PointCloud, params: AnalysisParams | None = None, *, progress: Progress = _noop
) -> AnalysisResult:
    """Run Laplacian, eigensolve and HKS on a cleaned cloud.

    Small connected components are dropped first (:mod:`hks.fragments`); the
    result's ``cloud`` is then the analysed subset.  BLAS runs single-threaded
    (:mod:`hks.determinism`): the same cloud gives the same bits on any machine.
    """
    p = params or AnalysisParams()
    if p.keep_parts == "separate":
        raise HKSError(
            "keep_parts='separate' makes a cloud of each part: split the scan with "
            "hks.pipeline.split_scan and analyse each part's points"
        )
    with deterministic_blas():
        t0 = time.perf_counter()
        progress("laplacian", _STAGE_START["laplacian"])
        op = _operator(cloud.points, p)
        cloud, op, rule = _drop_small_components(cloud, op, p)
        result = _analyze(cloud, op, p, progress, {"laplacian": time.perf_counter() - t0}, "points")
    result.diagnostics["fragments"] = rule.as_dict()
    return result


def _operator(points: np.ndarray, p: AnalysisParams) -> LaplacianOperator:
    return estimate_operator(
        points,
        method=p.method,
        n_neighbors=p.n_neighbors,
        t=p.t,
        t_factor=p.t_factor,
        t_rule=p.t_rule,
        kernel_radius=p.kernel_radius,
        normalization=p.normalization,
    )


def _drop_small_components(
    cloud: PointCloud, op: LaplacianOperator, p: AnalysisParams
) -> tuple[PointCloud, LaplacianOperator, ComponentRule]:
    """The cloud and operator without the components :mod:`hks.fragments` drops."""
    rule = component_rule(
        op.L,
        min_points=p.min_component_points,
        min_fraction=p.min_component_fraction,
        keep="largest" if p.keep_parts == "largest" else "all",  # "separate": refused above
    )
    message = rule.warning()
    if message is None:
        return cloud, op, rule
    kept = _subset(cloud, rule.keep, message)
    # the kept points' operator: a dropped island may have been a kNN neighbour
    return kept, _operator(kept.points, p), rule


def analyze_mesh(
    mesh: TriangleMesh, params: AnalysisParams | None = None, *, progress: Progress = _noop
) -> AnalysisResult:
    """The same analysis on a triangle mesh's own surface (a CAD model of the part).

    The mesh is welded and cleaned (:func:`hks.mesh.clean_mesh`), refined until
    about ``params.mesh_vertices`` vertices (:func:`hks.mesh.refine_mesh`), and
    its intrinsic Delaunay cotan Laplacian (:mod:`hks.mesh_laplacian`) takes the
    place of the point-cloud operator; spectrum, times, HKS and everything after
    are those of a cloud, on the vertices.  ``diagnostics["source"]`` is
    ``"mesh"``, and ``diagnostics["mesh"]`` says what cleaning and refinement did.
    ``cloud.input_index`` is -1 for the vertices that refinement added.
    """
    from .mesh_laplacian import mesh_operator

    p = params or AnalysisParams()
    progress("cleaning", _STAGE_START["cleaning"])
    cleaned = clean_mesh(mesh, max_points=p.max_points, min_vertices=3)
    refined = cleaned
    if p.mesh_vertices is not None:
        h = target_edge_length(cleaned.area, p.mesh_vertices)
        refined = refine_mesh(cleaned, h, max_vertices=p.max_points)
    warnings = list(refined.warnings)
    if refined.stats.get("refinement_capped"):
        warnings.append(
            f"mesh refinement stopped at {refined.n_vertices} vertices (the point limit "
            f"{p.max_points}): some edges are longer than {h:.3g}"
        )
    t0 = time.perf_counter()
    progress("laplacian", _STAGE_START["laplacian"])
    cloud = PointCloud(
        points=refined.vertices,
        input_index=np.asarray(refined.input_index, dtype=np.int64),
        n_input=refined.n_input,
        offset=refined.offset,
        n_duplicates=int(refined.stats.get("n_vertices_welded", 0)),
        n_outliers=0,
        format=mesh.format,
        warnings=tuple(warnings),
    )
    with deterministic_blas():  # as for points: the same bits on any machine
        op = mesh_operator(refined)
        result = _analyze(cloud, op, p, progress, {"laplacian": time.perf_counter() - t0}, "mesh")
    result.faces = np.asarray(refined.faces, dtype=np.int64)
    result.diagnostics["mesh"] = {
        **{k: v for k, v in refined.stats.items()},
        "n_faces": refined.n_faces,
        "n_vertices": refined.n_vertices,
        "area": refined.area,
    }
    result.input_map = _mesh_input_map(mesh, refined)
    return result


def _mesh_input_map(raw: TriangleMesh, refined: TriangleMesh) -> np.ndarray:
    """For every vertex row of the file, the analysed vertex that stands for it."""
    rep = np.full(raw.n_input, -1, dtype=np.int64)
    idx = np.asarray(refined.input_index)
    own = idx >= 0
    rep[idx[own]] = np.flatnonzero(own)
    missing = np.flatnonzero(rep < 0)
    if missing.size:  # welded duplicates and vertices no face used: the nearest vertex
        from scipy.spatial import cKDTree

        pts = np.asarray(raw.vertices, dtype=np.float64)[missing] - refined.offset
        bad = ~np.all(np.isfinite(pts), axis=1)
        pts[bad] = 0.0
        _, nearest = cKDTree(refined.vertices).query(pts, workers=-1)
        rep[missing] = nearest
    return rep


def _analyze(
    cloud: PointCloud,
    op: LaplacianOperator,
    p: AnalysisParams,
    progress: Progress,
    timings: dict[str, float],
    source: str,
) -> AnalysisResult:
    """Eigensolve, HKS and diagnostics of ``op`` on ``cloud`` (points or mesh vertices)."""
    progress("eigensolve", _STAGE_START["eigensolve"])
    t1 = time.perf_counter()
    n_centres = _basis_centres(cloud.points.shape[0], p, walled=op.sheet_graph is not None)
    # "auto" is laplacian_spectrum(op)'s own path (the README's): the reduced
    # basis by the same rule, the exact solve when its result is not sane
    basis: sparse.csr_matrix | str | None = "auto"
    if n_centres is None:
        basis = None
    elif p.eigensolver == "reduced" and op.points is not None:  # forced: no fallback
        basis = operator_basis(
            op.points,
            op.areas,
            op.L,
            op.sheet_graph,
            n_centres=n_centres,
            support=reduced_basis_support(n_centres, p.n_eigenpairs),
        )
    spec = laplacian_spectrum(
        op, n_eigenpairs=p.n_eigenpairs, seed=p.seed, basis=basis, n_centres=n_centres
    )
    timings["eigensolve"] = time.perf_counter() - t1
    progress("signature", _STAGE_START["signature"])
    t2 = time.perf_counter()
    times = (
        np.asarray(p.times, dtype=np.float64)
        if p.times is not None
        else default_times(spec, p.n_scales)
    )
    sig = heat_kernel_signature(spec, times, normalize=p.hks_normalize)
    if not np.all(np.isfinite(sig)):  # the core decides success: never store a NaN
        raise SolverError(
            "the heat kernel signature is not finite: the spectrum has negative "
            f"eigenvalues (smallest {spec.diagnostics.min_eigenvalue:.3g})",
            min_eigenvalue=spec.diagnostics.min_eigenvalue,
        )
    timings["signature"] = time.perf_counter() - t2
    progress("features", _STAGE_START["features"])
    frames = local_frames(cloud.points, min(p.n_neighbors, 12))
    # the seed's eps < rho/16: where the PCL's convergence proof stops covering
    # the cloud (sharp edges and corners), reported with every result
    t3 = time.perf_counter()
    sampling = sampling_criterion(cloud.points, spacing=op.spacing)
    timings["sampling_criterion"] = time.perf_counter() - t3
    warnings = [*cloud.warnings, *op.warnings, *spec.diagnostics.warnings]
    if sampling.warning:
        warnings.append(sampling.warning)
    diagnostics: dict[str, Any] = {
        "source": source,
        "spacing": op.spacing,
        "t": op.t,
        "method": op.method,
        "area": op.total_area,
        "components": spec.diagnostics.n_zero,
        "max_residual": spec.diagnostics.max_residual,
        "min_eigenvalue": spec.diagnostics.min_eigenvalue,
        "solver": spec.diagnostics.solver,
        "mean_degree": op.mean_degree,
        "n_boundary_points": op.n_boundary,
        "n_points_input": cloud.n_input,
        "n_points": int(cloud.points.shape[0]),
        "n_duplicates": cloud.n_duplicates,
        "sampling": sampling.as_dict(),
        # walls too thin for the sampling, beside the eps < rho/16 verdict
        "walls": WallReport(
            op.wall_thickness, op.spacing, op.thin_wall_fraction, int(cloud.points.shape[0])
        ).as_dict(),
        "timings": timings,
        "warnings": warnings,
    }
    return AnalysisResult(
        cloud=cloud,
        eigenvalues=spec.eigenvalues,
        eigenvectors=spec.eigenvectors,
        mass=spec.mass,
        times=times,
        signature=sig,
        neighbors=frames.neighbors,
        diagnostics=diagnostics,
        operator=op,
    )


def analyze_points(
    points: np.ndarray, params: AnalysisParams | None = None, *, progress: Progress = _noop
) -> AnalysisResult:
    """Prepare and clean raw points, then :func:`analyze_cloud`."""
    p = params or AnalysisParams()
    progress("cleaning", _STAGE_START["cleaning"])
    scaled, cloud, prep = _prepare(points, p)
    result = analyze_cloud(cloud, p, progress=progress)
    result.input_map = representatives(scaled, result.cloud)
    result.diagnostics["preparation"] = prep
    return result


def analyze_file(
    path: str,
    params: AnalysisParams | None = None,
    *,
    format: str | None = None,
    progress: Progress = _noop,
) -> AnalysisResult:
    """Read, prepare and clean a point-cloud file, then :func:`analyze_cloud`.

    Input indices are kept: they are rows of the file.  A mesh file (STL, OBJ,
    OFF, a PLY with faces) goes to :func:`analyze_mesh`.
    """
    from .io import load_file

    p = params or AnalysisParams()
    progress("reading", _STAGE_START["reading"])
    loaded = load_file(path, format=format, max_points=p.max_points)
    if loaded.faces is not None:
        mesh = TriangleMesh(
            vertices=loaded.points,
            faces=loaded.faces,
            format=loaded.format,
            warnings=tuple(loaded.warnings),
        )
        return analyze_mesh(mesh, p, progress=progress)
    progress("cleaning", _STAGE_START["cleaning"])
    scaled, cloud, prep = _prepare(loaded.points, p)
    cloud = replace(cloud, format=loaded.format, warnings=(*loaded.warnings, *cloud.warnings))
    result = analyze_cloud(cloud, p, progress=progress)
    result.input_map = representatives(scaled, result.cloud)
    result.diagnostics["preparation"] = prep
    return result


@dataclass(frozen=True)
class ScanParts:
    """A prepared scan split into its parts (``keep_parts="separate"``).

    Attributes
    ----------
    points : list of ndarray of shape (n_i, 3)
        Each part's points, largest part first, in the analysed unit (millimetres
        with ``units`` declared) and the input's frame: analysing them with
        ``remove_support_plane``, ``remove_outliers``, ``voxel_size`` and ``units``
        left out gives each part's analysis (the preparation was done here).
    rows : list of ndarray of shape (n_i,), int64
        The input row of each part's points.
    split : PartSplit
        The rule's verdict (sizes, dropped components, threshold).
    preparation : dict
        ``diagnostics["preparation"]`` of the scan (units, flying pixels, support plane).
    warnings : list of str
    n_input : int
    spacing : float
        The prepared scan's sampling size.
    """

    points: list[np.ndarray]
    rows: list[np.ndarray]
    split: PartSplit
    preparation: dict[str, Any]
    warnings: list[str]
    n_input: int
    spacing: float


def split_scan(points: np.ndarray, params: AnalysisParams | None = None) -> ScanParts:
    """Prepare raw points as :func:`analyze_points` does (units, cleaning, flying
    pixels, support plane) and split them into parts (:func:`hks.fragments.split_parts`:
    the connected components of the heat kernel's graph above ``min_part_points`` /
    ``min_part_fraction``).  Deterministic: the same points give the same parts, in
    the same order (largest first)."""
    p = params or AnalysisParams()
    _, cloud, prep = _prepare(points, p)
    return _split(cloud, prep, p)


def split_file(
    path: str, params: AnalysisParams | None = None, *, format: str | None = None
) -> ScanParts | None:
    """:func:`split_scan` of a point-cloud file; None for a mesh file (a model is one
    part: analyse it with :func:`analyze_file`)."""
    from .io import load_file

    p = params or AnalysisParams()
    loaded = load_file(path, format=format, max_points=p.max_points)
    if loaded.faces is not None:
        return None
    _, cloud, prep = _prepare(loaded.points, p)
    cloud = replace(cloud, warnings=(*loaded.warnings, *cloud.warnings))
    return _split(cloud, prep, p)


def _split(cloud: PointCloud, prep: dict[str, Any], p: AnalysisParams) -> ScanParts:
    with deterministic_blas():
        op = _operator(cloud.points, p)
    split = split_parts(op.L, min_points=p.min_part_points, min_fraction=p.min_part_fraction)
    order = np.arange(cloud.n_points)
    members = [order[split.labels == i] for i in range(split.n_parts)]
    return ScanParts(
        points=[np.ascontiguousarray(cloud.points[m] + cloud.offset) for m in members],
        rows=[np.asarray(cloud.input_index[m], dtype=np.int64) for m in members],
        split=split,
        preparation=prep,
        warnings=[*cloud.warnings, *op.warnings, *split.warnings()],
        n_input=cloud.n_input,
        spacing=float(op.spacing),
    )


def _prepare(
    points: np.ndarray, p: AnalysisParams
) -> tuple[np.ndarray, PointCloud, dict[str, Any]]:
    """Declared units, cleaning, flying pixels, support plane (hks.scanprep): the
    points in the analysed unit, the cleaned cloud and ``diagnostics["preparation"]``."""
    scaled, factor = to_canonical_units(points, p.units)
    min_points = max(30, p.n_neighbors + 1)
    cloud = clean_points(
        scaled,
        dedup_tolerance=p.dedup_tolerance,
        remove_outliers=p.remove_outliers,
        voxel_size=p.voxel_size * factor if p.voxel_size is not None else None,
        min_points=min_points,
        max_points=p.max_points,
    )
    prep: dict[str, Any] = {
        "units": CANONICAL_UNIT if p.units is not None else None,
        "declared_units": p.units,
        "scale": factor,
        "support_plane": None,
    }
    spacing = robust_spacing(cloud.points)
    lonely = isolated_points(cloud.points, spacing)
    prep["isolated_points"] = int(np.count_nonzero(lonely))
    if lonely.any() and cloud.n_points - int(lonely.sum()) >= min_points:
        n_lonely = int(lonely.sum())
        cloud = _subset(cloud, ~lonely, f"dropped {n_lonely} isolated points (flying pixels)")
    if p.remove_support_plane:
        plane = find_support_plane(cloud.points, spacing, seed=p.seed)
        prep["support_plane"] = plane.as_dict()
        if plane.n_removed and cloud.n_points - plane.n_removed >= min_points:
            cloud = _subset(cloud, ~plane.removed, plane.reason)
    return scaled, cloud, prep


def _subset(cloud: PointCloud, keep: np.ndarray, warning: str) -> PointCloud:
    return replace(
        cloud,
        points=np.ascontiguousarray(cloud.points[keep]),
        input_index=cloud.input_index[keep],
        warnings=(*cloud.warnings, warning),
    )
