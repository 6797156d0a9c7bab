"""Clouds: an uploaded point cloud and the summary of its analysis."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from .jobs import JobStatus
from .params import AnalysisParams


class CloudCreated(BaseModel):
    """Answer to an upload: where to poll (also in the ``Location`` header)."""

    cloud_id: str
    job_id: str
    status: JobStatus


class BBox(BaseModel):
    """Axis-aligned bounds of the cleaned points, in the client's coordinates."""

    min: tuple[float, float, float]
    max: tuple[float, float, float]


class Diagnostics(BaseModel):
    """Run-time checks of the analysis (the core may add fields; they pass through)."""

    model_config = ConfigDict(extra="allow")

    area: float | None = Field(default=None, description="Total mass: should be the surface area.")
    components: int | None = Field(default=None, description="Near-zero eigenvalues = components.")
    max_residual: float | None = Field(default=None, description="max ||L phi - lambda M phi||.")
    warnings: list[str] = Field(default_factory=list)


class CloudPart(BaseModel):
    """A part of a scan split with ``keep_parts="separate"``: a cloud of its own."""

    cloud_id: str
    job_id: str
    index: int = Field(description="0 the largest part, by decreasing size.")
    n_points: int = Field(description="Points of the part (its upload).")


class PartOf(BaseModel):
    """The scan a part was split from."""

    cloud_id: str = Field(description="The scan's cloud (deleting it leaves its parts).")
    index: int = Field(description="The part's index among the scan's parts (0 the largest).")


class CloudSummary(BaseModel):
    """One row of the cloud list."""

    cloud_id: str
    name: str | None
    status: JobStatus
    job_id: str
    created_at: datetime
    n_points: int | None = None


class CloudList(BaseModel):
    data: list[CloudSummary]
    next_cursor: str | None = Field(default=None, description="Pass as ?cursor= for the next page.")


class Cloud(BaseModel):
    """Metadata of one cloud; the analysis fields are null until its job succeeded."""

    cloud_id: str
    name: str | None
    status: JobStatus
    job_id: str
    created_at: datetime
    format: str
    size_bytes: int
    params: AnalysisParams
    tenant: str | None = Field(default=None, description="The tenant (factory) it belongs to.")
    pinned: bool = Field(default=False, description="Kept by retention whatever its age.")
    n_points_input: int | None = None
    n_points: int | None = None
    bbox: BBox | None = None
    offset: tuple[float, float, float] | None = Field(
        default=None, description="Centre subtracted before the analysis (points + offset = input)."
    )
    spacing: float | None = Field(default=None, description="Sampling size epsilon.")
    source: Literal["points", "mesh"] | None = Field(
        default=None,
        description="What was analysed: a point cloud, or a mesh's own triangles (STL, OBJ, "
        "OFF, PLY with faces).",
    )
    eigenvalues: list[float] | None = None
    times: list[float] | None = None
    diagnostics: Diagnostics | None = None
    labels: list[str] = Field(
        default_factory=list,
        description="The cloud's labels (upload field `labels`, PATCH, GET .../labels).",
    )
    parts: list[CloudPart] | None = Field(
        default=None,
        description="A scan uploaded with keep_parts=separate, once split: its parts, each a "
        "cloud of its own with its own job (the scan itself has no analysis results).",
    )
    part_of: PartOf | None = Field(
        default=None, description="A part of a split scan: the scan and the part's index."
    )
    extra: dict[str, Any] = Field(
        default_factory=dict, description="Further summaries (e.g. maxima counts)."
    )
