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


class MaximaKind(StrEnum):
    ONE_RING = "one_ring"
    PERSISTENT = "persistent"


class Maximum(BaseModel):
    point_index: int = Field(description="Row in the cleaned points.")
    input_index: int = Field(description="Row in the uploaded file.")
    xyz: tuple[float, float, float] = Field(description="Position in the client's coordinates.")
    value: float
    persistence: float | None = Field(default=None, description="Null for one-ring maxima.")


class Maxima(BaseModel):
    t: float
    scale: int
    kind: MaximaKind
    maxima: list[Maximum]
