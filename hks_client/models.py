"""Wire models of the analysis endpoints (similar, similarity, segments).

The service's own models (``api_schemas.analysis``) are used when this
installation has them; these follow the v1 contract in DESIGN.md and accept
extra fields, so a client keeps working against a newer server.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class _Open(BaseModel):
    model_config = ConfigDict(extra="allow")


class SimilarCloud(_Open):
    cloud_id: str
    name: str | None = None
    distance: float


class Similar(_Open):
    query: str
    results: list[SimilarCloud]


class Correspondence(_Open):
    a_index: int
    b_index: int
    score: float | None = None


class Similarity(_Open):
    distance: float
    correspondences: list[Correspondence] = []


class Segment(_Open):
    label: int
    size: int
    seed_point: int | None = None
    persistence: float | None = None


class Segments(_Open):
    labels: list[int]
    segments: list[Segment]
