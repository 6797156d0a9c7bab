"""Inspection: a scan compared with a reference part (``GET /v1/clouds/{scan}/compare/{ref}``)."""

from __future__ import annotations

from enum import StrEnum

from pydantic import BaseModel, Field

#: the default tolerance, as a fraction of the reference's bounding-box diagonal
DEFAULT_TOLERANCE_FRACTION = 0.005


class ReferenceKind(StrEnum):
    MESH = "mesh"  # signed distance to the uploaded triangle mesh
    POINTS = "points"  # signed distance to the fitted local surface of its points


class PoseSource(StrEnum):
    FEATURES = "features"  # found by HKS feature registration, then refined by ICP
    GIVEN = "given"  # the request's ?pose= (refined by ICP unless refine=false)


class Registration(BaseModel):
    source: PoseSource
    refined: bool = Field(description="Polished by trimmed point-to-plane ICP.")
    pose: list[list[float]] = Field(
        description="4x4 row-major rigid transform mapping the scan's coordinates (as "
        "uploaded) onto the reference's: x_ref = R x_scan + t."
    )
    residual: float = Field(
        description="Trimmed RMS point-to-plane distance of the ICP sample after the pose "
        "(best 80 % of the points), in the uploads' units."
    )


class DeviationRegion(BaseModel):
    """Connected scan points deviating beyond the tolerance to the same side."""

    # lists of 3, not tuples: nested fixed-length tuples (prefixItems) trip schema tools
    centre: list[float] = Field(
        min_length=3,
        max_length=3,
        description="Area-weighted centre, in the reference's coordinates.",
    )
    peak: list[float] = Field(
        min_length=3,
        max_length=3,
        description="The point of largest deviation, in the reference's coordinates.",
    )
    n_points: int
    area: float = Field(description="Sum of the points' areas (squared units of the uploads).")
    mean_deviation: float = Field(description="Signed, area-weighted.")
    max_deviation: float = Field(description="Signed: the deviation of largest magnitude.")


class Comparison(BaseModel):
    """Deviation of every analysed scan point from the reference, after registration.

    Deviations are signed distances in the uploads' units: positive outside the
    reference (material added), negative inside (material missing)."""

    scan: str
    reference: str
    reference_kind: ReferenceKind
    tolerance: float = Field(description="In the uploads' units (the default is documented).")
    registration: Registration
    n_points: int = Field(description="Scan points compared (the analysed points).")
    rms: float
    mean: float = Field(description="Mean signed deviation.")
    p95: float = Field(description="95th percentile of |deviation|.")
    max: float = Field(description="Largest |deviation|.")
    within_tolerance: float = Field(description="Fraction of points with |deviation| <= tolerance.")
    n_regions: int = Field(description="Out-of-tolerance regions of >= 4 points, in all.")
    isolated_points: int = Field(
        description="Out-of-tolerance points in smaller regions (noise spikes), not listed."
    )
    regions: list[DeviationRegion] = Field(description="Largest area first, up to max_regions.")
