"""Errors raised by the core library.

::

    HKSError                      base of everything the core raises on purpose
    ├── InvalidCloudError         the input is not a usable point cloud (format, NaN/Inf, shape)
    │   ├── UnsupportedFormatError    the file format is not one we read
    │   └── TooFewPointsError         fewer points than the neighbourhood needs
    ├── DegenerateGeometryError   points exist but span no surface (identical, collinear)
    └── SolverError               the eigensolver failed; carries any partial result

Each error carries the data a caller needs to explain it (``detail`` is a sentence
a person understands; the attributes are machine-readable).
"""

from __future__ import annotations

from typing import Any


class HKSError(Exception):
    """Base class of errors raised deliberately by :mod:`hks`."""

    code = "hks_error"

    def __init__(self, detail: str, **data: Any) -> None:
        super().__init__(detail)
        self.detail = detail
        self.data = data


class InvalidCloudError(HKSError):
    """The input cannot be read as a point cloud."""

    code = "invalid_cloud"


class UnsupportedFormatError(InvalidCloudError):
    """The file's format is not one of the supported ones."""

    code = "unsupported_format"


class TooFewPointsError(InvalidCloudError):
    """The cloud has fewer points than the analysis needs."""

    code = "too_few_points"

    def __init__(self, detail: str, *, n_points: int, required: int) -> None:
        super().__init__(detail, n_points=n_points, required=required)
        self.n_points = n_points
        self.required = required


class DegenerateGeometryError(HKSError):
    """The points do not sample a two-dimensional surface."""

    code = "degenerate_geometry"


class SolverError(HKSError):
    """The eigensolver did not converge.

    ``partial`` holds whatever was computed before the failure (for example the
    eigenvalues of a fallback that converged for fewer eigenpairs), or ``None``.
    """

    code = "solver_failed"

    def __init__(self, detail: str, *, partial: Any = None, **data: Any) -> None:
        super().__init__(detail, **data)
        self.partial = partial
