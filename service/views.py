"""Records -> wire models, and the lookups every route shares."""

from __future__ import annotations

from datetime import datetime

from api_schemas.clouds import BBox, Cloud, CloudSummary, Diagnostics
from api_schemas.jobs import Job, JobError, JobStatus
from api_schemas.params import AnalysisParams
from jobs import ids
from jobs.errors import CloudNotFound, JobNotFound
from jobs.records import CloudRecord, JobRecord

from .errors import ResultNotReady
from .state import AppState


def _dt(value: str | None) -> datetime | None:
    return datetime.fromisoformat(value) if value else None


def job_view(j: JobRecord) -> Job:
    err = JobError(code=j.error_code, detail=j.error_detail or "") if j.error_code else None
    return Job(
        job_id=j.job_id,
        cloud_id=j.cloud_id,
        status=j.status,
        # a queued job (new, or waiting for a retry) is in the "queued" stage
        stage="queued" if j.status == JobStatus.QUEUED else j.stage,
        progress=j.progress,
        error=err,
        attempts=j.attempts,
        created_at=datetime.fromisoformat(j.created_at),
        started_at=_dt(j.started_at),
        finished_at=_dt(j.finished_at),
        worker=j.worker,
    )


def summary_view(c: CloudRecord, j: JobRecord) -> CloudSummary:
    return CloudSummary(
        cloud_id=c.cloud_id,
        name=c.name,
        status=j.status,
        job_id=c.job_id,
        created_at=datetime.fromisoformat(c.created_at),
        n_points=(c.summary or {}).get("n_points"),
    )


def cloud_view(c: CloudRecord, j: JobRecord, labels: list[str] | None = None) -> Cloud:
    s = c.summary or {}
    bbox = BBox(min=s["bbox"]["min"], max=s["bbox"]["max"]) if "bbox" in s else None
    diag = Diagnostics.model_validate(s["diagnostics"]) if "diagnostics" in s else None
    return Cloud(
        cloud_id=c.cloud_id,
        name=c.name,
        status=j.status,
        job_id=c.job_id,
        created_at=datetime.fromisoformat(c.created_at),
        format=c.format,
        size_bytes=c.size_bytes,
        params=AnalysisParams.model_validate(c.params),
        n_points_input=s.get("n_points_input"),
        n_points=s.get("n_points"),
        bbox=bbox,
        offset=s.get("offset"),
        spacing=s.get("spacing"),
        eigenvalues=s.get("eigenvalues"),
        times=s.get("times"),
        diagnostics=diag,
        labels=labels or [],
        extra=s.get("extra", {}),
    )


def get_job(state: AppState, job_id: str) -> JobRecord:
    rec = state.records.get_job(job_id) if ids.is_valid(job_id, "job") else None
    if rec is None:
        raise JobNotFound(job_id)
    return state.queue.reconcile(rec)


def get_cloud(state: AppState, cloud_id: str) -> tuple[CloudRecord, JobRecord]:
    rec = state.records.get_cloud(cloud_id) if ids.is_valid(cloud_id, "cld") else None
    if rec is None:
        raise CloudNotFound(cloud_id)
    job = state.records.get_job(rec.job_id)
    if job is None:  # deleted between the two reads
        raise CloudNotFound(cloud_id)
    return rec, state.queue.reconcile(job)


def ready_cloud(state: AppState, cloud_id: str) -> CloudRecord:
    """The cloud, if its analysis has succeeded; else 409 with the job's status."""
    rec, job = get_cloud(state, cloud_id)
    if job.status != JobStatus.SUCCEEDED or rec.summary is None:
        raise ResultNotReady(cloud_id, job.job_id, job.status.value)
    return rec
