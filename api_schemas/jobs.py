"""Jobs: one analysis of one uploaded cloud."""

from __future__ import annotations

from datetime import datetime
from enum import StrEnum

from pydantic import BaseModel, Field


class JobStatus(StrEnum):
    """Life of a job: queued -> running -> succeeded | failed | canceled.

    A retried job goes from running back to queued; ``attempts`` counts runs.
    """

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELED = "canceled"


TERMINAL_STATUSES = frozenset({JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELED})

#: the stage of a succeeded job (a failed one keeps the stage it failed in)
FINAL_STAGE = "done"
#: stages a job reports, in order: queued, the pipeline's and the worker's storing
#: while it runs, then FINAL_STAGE once it succeeded
STAGES = (
    "queued",
    "reading",
    "cleaning",
    "laplacian",
    "eigensolve",
    "signature",
    "features",
    "storing",
    FINAL_STAGE,
)


class JobError(BaseModel):
    """Why a job failed: a machine-readable ``code`` and a sentence for people."""

    code: str = Field(examples=["too_few_points"])
    detail: str


class Job(BaseModel):
    job_id: str
    cloud_id: str
    status: JobStatus
    stage: str | None = Field(
        default=None,
        description="'queued', then one of the stages while running; 'done' once "
        "succeeded; a failed job's is the stage it failed in.",
    )
    progress: float = Field(default=0.0, ge=0.0, le=1.0)
    error: JobError | None = Field(
        default=None,
        description="Set when failed; while a retry is queued, the error of the last attempt.",
    )
    attempts: int = Field(default=0, ge=0, description="Runs started so far (retries included).")
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    worker: str | None = Field(
        default=None, description="Name of the worker that ran the last attempt."
    )
