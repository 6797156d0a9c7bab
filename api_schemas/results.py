"""Results of an analysis: points, signature, maxima."""

from __future__ import annotations

from enum import StrEnum

from pydantic import BaseModel, Field


class Points(BaseModel):
    """Cleaned points in the client's coordinates and the input row each came from."""

    points: list[tuple[float, float, float]]
    input_index: list[int]
    offset: tuple[float, float, float]


class Signature(BaseModel):
    """HKS values, shape (n_points, n_times), at the selected scales."""

    times: list[float]
    scales: list[int] = Field(description="Indices of the selected times among the stored ones.")
    values: list[list[float]]


class Normals(BaseModel):
    """Unit normals of the cleaned points (same rows as ``Points``), oriented outwards."""

    # (n, 3) rows; a list, not a tuple, per row: the OpenAPI of nested fixed-length
    # tuples (prefixItems) trips schema tools (tests/reliability/test_fuzz_schema.py)
    normals: list[list[float]] = Field(description="(n, 3): one unit normal a point.")


class MaximaKind(StrEnum):
    ONE_RING = "one_ring"
    PERSISTENT = "persistent"


class Maximum(BaseModel):
    point_index: int = Field(description="Row in the cleaned points.")
    input_index: int = Field(description="Row in the uploaded file.")
    xyz: tuple[float, float, float] = Field(description="Position in the client's coordinates.")
    value: float
    persistence: float | None = Field(
        default=None,
        description="Null for one-ring maxima; for persistent ones null means infinite "
        "(the global maximum).",
    )
    relative_persistence: float | None = Field(
        default=None, description="persistence / value range of the HKS at this scale."
    )
    refined_xyz: tuple[float, float, float] | None = Field(
        default=None, description="Sub-sample position of the maximum (client's coordinates)."
    )
    refinement: str | None = Field(
        default=None, description="How refined_xyz was made: sample|fit|surface|edge|corner."
    )
    scale_range: tuple[float, float] | None = Field(
        default=None, description="First and last time of the maximum's track across scales."
    )


class Maxima(BaseModel):
    t: float
    scale: int
    kind: MaximaKind
    maxima: list[Maximum]
