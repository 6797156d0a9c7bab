"""hks: Heat Kernel Signatures of raw point clouds.

A leaf library (numpy, scipy, numba; Open3D only for optional I/O), usable on its
own::

    from hks import (read_point_cloud, point_cloud_laplacian, laplacian_spectrum,
                     default_times, heat_kernel_signature)

    cloud = read_point_cloud("part.ply")
    op = point_cloud_laplacian(cloud.points, method="spcl")   # L, M = op also works
    spec = laplacian_spectrum(op, n_eigenpairs=100, seed=0)   # the pipeline's fast solve
    times = default_times(spec, n_scales=100)
    H = heat_kernel_signature(spec, times)        # (n_points, n_times)
"""

from .cleaning import PointCloud, clean_points
from .errors import (
    DegenerateGeometryError,
    HKSError,
    InvalidCloudError,
    SolverError,
    TooFewPointsError,
    UnsupportedFormatError,
)
from .io import read_mesh, read_point_cloud
from .laplacian import LaplacianOperator, estimate_operator, point_cloud_laplacian
from .mesh import TriangleMesh
from .mesh_laplacian import mesh_laplacian
from .one_ring import one_ring_maxima
from .pipeline import (
    AnalysisParams,
    AnalysisResult,
    analyze_cloud,
    analyze_file,
    analyze_mesh,
    analyze_points,
)
from .signature import default_times, heat_kernel_signature, scale_invariant_signature
from .spectrum import Spectrum, SpectrumDiagnostics, laplacian_spectrum

__all__ = [
    "AnalysisParams",
    "AnalysisResult",
    "DegenerateGeometryError",
    "HKSError",
    "InvalidCloudError",
    "LaplacianOperator",
    "PointCloud",
    "SolverError",
    "Spectrum",
    "SpectrumDiagnostics",
    "TooFewPointsError",
    "TriangleMesh",
    "UnsupportedFormatError",
    "analyze_cloud",
    "analyze_file",
    "analyze_mesh",
    "analyze_points",
    "clean_points",
    "default_times",
    "estimate_operator",
    "heat_kernel_signature",
    "laplacian_spectrum",
    "mesh_laplacian",
    "one_ring_maxima",
    "point_cloud_laplacian",
    "read_mesh",
    "read_point_cloud",
    "scale_invariant_signature",
]
