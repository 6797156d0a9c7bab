"""Shape analysis: persistent maxima extras, highlights, similarity, segments, embedding.

The maxima response itself is ``results.Maxima`` (its rows carry the optional
persistence fields); everything else of the analysis issue is here.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StringConstraints, model_validator
from pydantic.json_schema import SkipJsonSchema

MAX_LABELS = 32
MAX_LABEL_LENGTH = 100


class MatchMode(StrEnum):
    GLOBAL = "global"
    PARTIAL = "partial"


class EmbeddingMethod(StrEnum):
    MDS = "mds"
    ISOMAP = "isomap"


class MaximaCut(StrEnum):
    THRESHOLD = "threshold"
    GAP = "gap"


class HighlightPoint(BaseModel):
    point_index: int
    input_index: int
    xyz: tuple[float, float, float] = Field(description="In the client's coordinates.")
    value: float


class Highlights(BaseModel):
    """Points whose HKS at ``t`` is above the ``quantile`` (the paper's Figure 1)."""

    t: float
    scales: list[int] = Field(description="Stored scale(s) used: one, or two interpolated.")
    interpolated: bool
    quantile: float
    threshold: float = Field(description="The HKS value at the quantile.")
    count: int
    points: list[HighlightPoint] = Field(description="By decreasing value.")


class SimilarResult(BaseModel):
    cloud_id: str
    name: str | None
    distance: float
    labels: list[str] = Field(default_factory=list)
    pose: list[list[float]] | None = Field(
        default=None,
        description="mode=partial: the rigid 4x4 transform mapping the scan onto this "
        "library cloud, in the uploaded files' coordinates (after declared units: mm): "
        "x_library = pose @ [x_scan, 1].  Null for clouds not registered.",
    )
    residual: float | None = Field(
        default=None,
        description="mode=partial: trimmed RMS point-to-plane distance of the scan on the "
        "library cloud under the pose, in units of the scan's sampling size (the distance).",
    )
    overlap: float | None = Field(
        default=None,
        description="mode=partial: fraction of the scan within two sample spacings of the "
        "library cloud under the pose.",
    )
    support_residual: float | None = Field(
        default=None,
        description="mode=partial: RMS point-to-plane distance of all of the scan's sample "
        "to the library cloud under the pose, a point off it counting two sample spacings, "
        "in scan spacings (the first side of the distance).",
    )
    unseen: float | None = Field(
        default=None,
        description="mode=partial: fraction of the library cloud's surface visible from the "
        "scan's view direction(s) under the pose that no scan point explains (the second "
        "side of the distance: a larger variant of the scanned part shows surface the "
        "scan lacks).",
    )


class Similar(BaseModel):
    query: str
    mode: MatchMode
    scale_invariant: bool
    library_size: int = Field(description="Clouds ranked (the query excluded).")
    results: list[SimilarResult] = Field(description="Nearest first.")


class SimilarityRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    a: str = Field(description="Cloud id; the partial scan in mode=partial.")
    b: str = Field(description="Cloud id; the complete model in mode=partial.")
    mode: MatchMode = MatchMode.GLOBAL
    scale_invariant: bool = Field(
        default=False, description="Global distance ignores size (parts in other units)."
    )


class Correspondence(BaseModel):
    a_index: int = Field(description="Point index in a.")
    b_index: int = Field(description="Point index in b.")
    score: float = Field(description="exp(-d / 0.1) of the local descriptor distance, (0, 1].")
    a_input_index: int
    b_input_index: int
    a_xyz: tuple[float, float, float]
    b_xyz: tuple[float, float, float]


class Similarity(BaseModel):
    a: str
    b: str
    mode: MatchMode
    distance: float | None = Field(
        description="Global: descriptor distance; partial: directed feature distance a -> b "
        "(null when a side has no features)."
    )
    correspondences: list[Correspondence] = Field(description="By decreasing score.")


class SegmentInfo(BaseModel):
    label: int
    size: int
    seed_point: int
    seed_input_index: int
    seed_xyz: tuple[float, float, float]
    area: float
    persistence: float | None = Field(description="Null (infinite) for the global maximum.")


class Segments(BaseModel):
    t: float
    scale: int
    threshold: float = Field(description="Absolute ToMATo threshold used (HKS units).")
    source: str = Field(description="precomputed (default cut) or computed (custom threshold).")
    labels: list[int] = Field(description="Segment label of every point (point order).")
    segments: list[SegmentInfo] = Field(description="By decreasing persistence (label order).")


#: one label: 1 to MAX_LABEL_LENGTH characters, not only blanks (it is stored stripped)
#: control and format characters (C0, DEL, C1, soft hyphen, zero-width, line/paragraph
#: separators, bidi controls, BOM): refused in names and labels, which other stations'
#: terminals and logs print
CONTROL_CHARS = (
    "\x00-\x1f\x7f-\x9f\u00ad\u0600-\u0605\u061c\u06dd\u070f\u180e"
    "\u200b-\u200f\u2028-\u202e\u2060-\u206f\ufeff\ufff9-\ufffb"
)
#: a label: some non-space text, no control characters (the schema says what the API checks)
LABEL_PATTERN = f"^[^{CONTROL_CHARS}]*[^{CONTROL_CHARS}\\s][^{CONTROL_CHARS}]*$"
Label = Annotated[
    str, StringConstraints(min_length=1, max_length=MAX_LABEL_LENGTH, pattern=LABEL_PATTERN)
]


class LabelsUpdate(BaseModel):
    """``PATCH /v1/clouds/{id}``: labels, pinned, or both (at least one)."""

    # at least one of the two, neither null: the schema says what the handler checks
    model_config = ConfigDict(extra="forbid", json_schema_extra={"minProperties": 1})

    labels: Annotated[list[Label], Field(max_length=MAX_LABELS)] | SkipJsonSchema[None] = None
    pinned: StrictBool | SkipJsonSchema[None] = Field(
        default=None,
        description="A pinned cloud is never removed by retention (the library's references).",
    )

    @model_validator(mode="before")
    @classmethod
    def _no_nulls(cls, data: Any) -> Any:
        # absent means "leave as is"; an explicit null is not a value of either field
        if isinstance(data, dict):
            nulls = sorted(k for k, v in data.items() if v is None)
            if nulls:
                raise ValueError(f"{', '.join(nulls)} may be left out, not null")
        return data


class CloudLabels(BaseModel):
    cloud_id: str
    labels: list[str]
    pinned: bool = False


class EmbeddedCloud(BaseModel):
    cloud_id: str
    name: str | None
    labels: list[str]
    coords: list[float]


class Embedding(BaseModel):
    method: EmbeddingMethod
    dim: int
    scale_invariant: bool
    points: list[EmbeddedCloud]


class Neighbor(BaseModel):
    cloud_id: str
    name: str | None
    label: str | None
    distance: float


class Classification(BaseModel):
    cloud_id: str
    label: str | None = Field(description="Null when no library cloud is labelled.")
    confidence: float
    votes: dict[str, float]
    neighbors: list[Neighbor] = Field(description="The labelled neighbours that voted.")
