"""The wire contract of hks-service (HTTP API v1), as pydantic models.

Shared by ``service`` (which validates requests and serialises responses) and
``worker`` (which validates the analysis parameters it is handed).  This package
imports nothing of ours: it is the bottom of the dependency graph, so the same
models can be given to client authors.

One module per concept: ``params`` (analysis parameters), ``jobs``, ``clouds``,
``results`` (points, signature, maxima), ``problems`` (RFC 9457 errors) and
``health``.  Later concepts (similarity, segments) add their own module.
"""

from .clouds import BBox, Cloud, CloudCreated, CloudList, CloudSummary, Diagnostics
from .health import Health, Readiness
from .jobs import FINAL_STAGE, STAGES, TERMINAL_STATUSES, Job, JobError, JobStatus
from .params import AnalysisParams
from .problems import Problem
from .results import Maxima, MaximaKind, Maximum, Points, Signature

__all__ = [
    "FINAL_STAGE",
    "STAGES",
    "TERMINAL_STATUSES",
    "AnalysisParams",
    "BBox",
    "Cloud",
    "CloudCreated",
    "CloudList",
    "CloudSummary",
    "Diagnostics",
    "Health",
    "Job",
    "JobError",
    "JobStatus",
    "Maxima",
    "MaximaKind",
    "Maximum",
    "Points",
    "Problem",
    "Readiness",
    "Signature",
]
