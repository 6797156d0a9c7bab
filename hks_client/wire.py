"""The wire models the client parses: the server's own (``api_schemas``), one source
of truth, kept tolerant of what a newer server may add.

The response models ignore unknown fields already (pydantic's default), except
where a request model is nested in a response: ``Cloud.params`` is an
``AnalysisParams``, which *forbids* unknown keys so that a client's typo is
refused.  A server with a new parameter would then break every ``cloud()``
call, so the client reads ``params`` with a subclass that ignores them; the
server's models stay as strict as they are.
"""

from __future__ import annotations

from pydantic import ConfigDict

from api_schemas.analysis import (
    Classification,
    CloudLabels,
    Embedding,
    Highlights,
    Segments,
    Similar,
    Similarity,
)
from api_schemas.clouds import Cloud as _ServerCloud
from api_schemas.clouds import CloudCreated, CloudList, CloudSummary
from api_schemas.health import Health, Readiness
from api_schemas.jobs import Job
from api_schemas.params import AnalysisParams
from api_schemas.results import Maxima

__all__ = [
    "AnalysisParams",
    "Classification",
    "Cloud",
    "CloudCreated",
    "CloudLabels",
    "CloudList",
    "CloudSummary",
    "Embedding",
    "Health",
    "Highlights",
    "Job",
    "Maxima",
    "Readiness",
    "ReportedParams",
    "Segments",
    "Similar",
    "Similarity",
]


class ReportedParams(AnalysisParams):
    """``AnalysisParams`` as a server reports them: unknown keys ignored, not refused."""

    model_config = ConfigDict(extra="ignore", frozen=True)


class Cloud(_ServerCloud):
    """``api_schemas.clouds.Cloud`` with ``params`` read by :class:`ReportedParams`."""

    params: ReportedParams
