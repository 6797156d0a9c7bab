"""The whole analysis of one cloud: points -> Laplacian -> spectrum -> HKS.

This is what the worker runs, and what a notebook user calls to get everything
the service would store.  ``progress(stage, fraction)`` is called at each stage
boundary; stages are, in order, ``STAGES``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from .cleaning import PointCloud, clean_points, representatives
from .errors import HKSError
from .laplacian import (
    DEFAULT_AREA_NEIGHBORS,
    DEFAULT_T_FACTOR,
    MIN_WALL_SPACINGS,
    LaplacianOperator,
    Method,
    Normalization,
    TimeRule,
    estimate_operator,
)
from .neighbors import local_frames
from .reduced_basis import partition_of_unity_basis
from .sampling_criterion import sampling_criterion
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


# Reduced-basis eigensolve (hks.reduced_basis) above this many points per centre.
# Sphere, 100 eigenpairs, same run: at 100k points 1000 centres gave 0.034 % mean /
# 0.081 % max error on the first 24 eigenvalues with a 3.5 s solve, 2000 centres
# 0.092 % / 0.184 % in 16 s, and shift-invert on the full SPCL 0.11 % in ~40 s; at
# 1M points 1000 centres give 0.07 % / 0.14 %.
CENTRES_PER_EIGENPAIR = 10
REDUCED_MIN_POINTS_PER_CENTRE = 8


def use_reduced_basis(n_points: int, params: AnalysisParams) -> bool:
    """Whether the pipeline solves in the reduced basis (``eigensolver="auto"``)."""
    if params.eigensolver == "exact":
        return False
    if params.eigensolver == "reduced":
        return True
    if params.eigensolver != "auto":
        raise HKSError(f"unknown eigensolver {params.eigensolver!r}; use auto, exact or reduced")
    n_centres = params.n_centres or CENTRES_PER_EIGENPAIR * params.n_eigenpairs
    return n_points >= REDUCED_MIN_POINTS_PER_CENTRE * n_centres


def _noop(stage: str, fraction: float) -> None:
    return None


def analyze_cloud(
    cloud: PointCloud, params: AnalysisParams | None = None, *, progress: Progress = _noop
) -> AnalysisResult:
    """Run Laplacian, eigensolve and HKS on a cleaned cloud."""
    p = params or AnalysisParams()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    progress("laplacian", _STAGE_START["laplacian"])
    op = estimate_operator(
        cloud.points,
        method=p.method,
        n_neighbors=p.n_neighbors,
        t=p.t,
        t_factor=p.t_factor,
        t_rule=p.t_rule,
        kernel_radius=p.kernel_radius,
        normalization=p.normalization,
    )
    timings["laplacian"] = time.perf_counter() - t0
    progress("eigensolve", _STAGE_START["eigensolve"])
    t1 = time.perf_counter()
    basis = None
    if use_reduced_basis(cloud.points.shape[0], p):
        n_centres = p.n_centres or CENTRES_PER_EIGENPAIR * p.n_eigenpairs
        basis = partition_of_unity_basis(cloud.points, op.areas, n_centres=n_centres)
    spec = laplacian_spectrum(op.L, op.M, n_eigenpairs=p.n_eigenpairs, seed=p.seed, basis=basis)
    timings["eigensolve"] = time.perf_counter() - t1
    progress("signature", _STAGE_START["signature"])
    t2 = time.perf_counter()
    times = (
        np.asarray(p.times, dtype=np.float64)
        if p.times is not None
        else default_times(spec, p.n_scales)
    )
    sig = heat_kernel_signature(spec, times, normalize=p.hks_normalize)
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
        "walls": wall_diagnostics(op),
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


def wall_diagnostics(op: LaplacianOperator) -> dict[str, Any]:
    """The thinnest wall found and whether the sampling resolves it (JSON-ready).

    ``thickness`` is None when no wall thinner than the neighbourhood was seen;
    ``spacing_needed`` is the spacing at which the wall is ``MIN_WALL_SPACINGS``
    spacings thick (None when it is already).
    """
    wall = op.wall_thickness
    if not math.isfinite(wall):
        return {
            "thickness": None,
            "spacings": None,
            "fraction_of_points": op.thin_wall_fraction,
            "resolved": True,
            "spacing_needed": None,
        }
    resolved = wall >= MIN_WALL_SPACINGS * op.spacing
    return {
        "thickness": wall,
        "spacings": wall / op.spacing,
        "fraction_of_points": op.thin_wall_fraction,
        "resolved": bool(resolved),
        "spacing_needed": None if resolved else wall / MIN_WALL_SPACINGS,
    }


def analyze_points(
    points: np.ndarray, params: AnalysisParams | None = None, *, progress: Progress = _noop
) -> AnalysisResult:
    """Clean raw points, then :func:`analyze_cloud`."""
    p = params or AnalysisParams()
    progress("cleaning", _STAGE_START["cleaning"])
    cloud = _clean(points, p)
    result = analyze_cloud(cloud, p, progress=progress)
    result.input_map = representatives(points, cloud)
    return result


def analyze_file(
    path: str,
    params: AnalysisParams | None = None,
    *,
    format: str | None = None,
    progress: Progress = _noop,
) -> AnalysisResult:
    """Read and clean a point-cloud file, then :func:`analyze_cloud` (input indices kept)."""
    from .io import load_file

    p = params or AnalysisParams()
    progress("reading", _STAGE_START["reading"])
    loaded = load_file(path, format=format, max_points=p.max_points)
    progress("cleaning", _STAGE_START["cleaning"])
    cloud = _clean(loaded.points, p)
    cloud = replace(cloud, format=loaded.format, warnings=(*loaded.warnings, *cloud.warnings))
    result = analyze_cloud(cloud, p, progress=progress)
    result.input_map = representatives(loaded.points, cloud)
    return result


def _clean(points: np.ndarray, p: AnalysisParams) -> PointCloud:
    return clean_points(
        points,
        dedup_tolerance=p.dedup_tolerance,
        remove_outliers=p.remove_outliers,
        voxel_size=p.voxel_size,
        min_points=max(30, p.n_neighbors + 1),
        max_points=p.max_points,
    )
