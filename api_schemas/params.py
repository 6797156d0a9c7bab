"""Analysis parameters: what a client may tune, with bounds and defaults.

Field names and defaults are those of :class:`hks.pipeline.AnalysisParams`
(a test holds the two together), so the worker maps one onto the other by
name.  The bounds are the service's, not the library's: they keep one job
from taking the machine (eigenpairs, scales, neighbours), and reject values
that cannot mean anything (non-positive times).
"""

from __future__ import annotations

import itertools
import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Method = Literal["spcl", "pcl", "spcl_average", "robust"]
TimeRule = Literal["factor", "absolute", "theory"]
Normalization = Literal["moment", "analytic"]
HKSNormalize = Literal["heat_trace"]
Eigensolver = Literal["auto", "exact", "reduced"]
KeepParts = Literal["all", "largest", "separate"]
Units = Literal["mm", "m", "in"]


class AnalysisParams(BaseModel):
    """Tunables of one analysis; every field has a default that works untuned."""

    # unknown keys are a client's typo far more often than a feature: reject them
    model_config = ConfigDict(extra="forbid", frozen=True)

    method: Method = Field(
        default="spcl", description="Laplacian estimator; spcl is the symmetric PCL."
    )
    n_eigenpairs: int = Field(
        default=100, ge=2, le=500, description="Smallest eigenpairs computed."
    )
    n_scales: int = Field(
        default=100,
        ge=1,
        le=1000,
        description="Log-spaced HKS times (ignored when `times` is given).",
    )
    times: list[float] | None = Field(
        default=None,
        min_length=1,
        max_length=1000,
        description="Explicit HKS times, positive, increasing.",
    )
    n_neighbors: int = Field(
        default=24, ge=8, le=64, description="Neighbours of each point's local Delaunay star."
    )
    t: float | None = Field(default=None, gt=0, description="Absolute heat time of the kernel.")
    t_factor: float = Field(default=2.0, gt=0, le=1e3, description="t = t_factor * spacing^2.")
    t_rule: TimeRule | None = None
    kernel_radius: float | None = Field(
        default=None,
        ge=1.0,
        le=10.0,
        description="Gaussian truncation in units of sqrt(2 t) (default: the method's).",
    )
    normalization: Normalization | None = None
    eigensolver: Eigensolver = Field(
        default="auto", description="exact shift-invert, or a reduced basis for big clouds."
    )
    n_centres: int | None = Field(
        default=None, ge=10, le=50_000, description="Centres of the reduced basis (default: 20 k)."
    )
    hks_normalize: HKSNormalize | None = None
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    dedup_tolerance: float = Field(default=1e-6, ge=0)
    remove_outliers: bool = False
    voxel_size: float | None = Field(default=None, gt=0)
    max_points: int | None = Field(
        default=None, ge=30, description="Upper bound on points kept (the server caps it)."
    )
    min_component_points: int = Field(
        default=50,
        ge=1,
        le=100_000,
        description="Connected components with fewer points (and fewer than "
        "min_component_fraction of the cloud) are dropped from the analysis with a warning.",
    )
    min_component_fraction: float = Field(
        default=0.01,
        ge=0,
        le=1,
        description="Relative size below which a connected component is dropped.",
    )
    keep_parts: KeepParts = Field(
        default="all",
        description="all: every component above the size rule, analysed together; largest: "
        "the largest only; separate: every component above min_part_points / "
        "min_part_fraction becomes a part, a cloud of its own (the scan's `parts`).",
    )
    min_part_points: int = Field(
        default=500,
        ge=31,
        le=10_000_000,
        description="keep_parts=separate: components with fewer points (and fewer than "
        "min_part_fraction of the scan) make no part.  More than n_eigenpairs.",
    )
    min_part_fraction: float = Field(
        default=0.02,
        ge=0,
        le=1,
        description="keep_parts=separate: relative size below which a component makes no part.",
    )
    remove_support_plane: bool = Field(
        default=False,
        description="Remove the plane a part was scanned on (RANSAC; only a plane with the "
        "part on one side that surrounds and reaches beyond the part's footprint).  Off by "
        "default: without a table, a top face around a hub, wall or hole seen from above "
        "looks like one (18 of 90 simulated views, bench/support_plane.py).",
    )
    units: Units | None = Field(
        default=None,
        description="Units of the uploaded coordinates (mm, m, in): scaled to millimetres, "
        "so scans and models in other units compare. None: analysed as given.",
    )
    mesh_vertices: int | None = Field(
        default=20000,
        ge=100,
        le=10_000_000,
        description="A mesh upload (STL, OBJ, OFF, PLY with faces) is refined until about this "
        "many vertices (never above max_points); null analyses its own vertices only.",
    )

    @field_validator("times")
    @classmethod
    def _times_increasing(cls, v: list[float] | None) -> list[float] | None:
        if v is None:
            return v
        if not all(math.isfinite(x) and x > 0 for x in v):
            raise ValueError("times must be finite and positive")
        if any(b <= a for a, b in itertools.pairwise(v)):
            raise ValueError("times must be strictly increasing")
        return v

    @model_validator(mode="after")
    def _t_rule_consistent(self) -> AnalysisParams:
        if self.t_rule == "absolute" and self.t is None:
            raise ValueError("t_rule 'absolute' needs t")
        return self

    @model_validator(mode="after")
    def _parts_can_be_analysed(self) -> AnalysisParams:
        # a part is analysed like an upload: it needs more points than eigenpairs
        if self.keep_parts == "separate" and self.min_part_points <= self.n_eigenpairs:
            raise ValueError(
                f"min_part_points ({self.min_part_points}) must exceed n_eigenpairs "
                f"({self.n_eigenpairs}): each part is analysed on its own"
            )
        return self
