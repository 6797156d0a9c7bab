"""Records -> wire models, and the lookups every route shares.

Every lookup is scoped to the caller's tenant (``visible``): a cloud or job of
another tenant raises the same ``NotFound`` as one that does not exist, so that
ids cannot be probed across tenants.  Routes never read a record by id
themselves; they go through ``get_cloud`` / ``ready_cloud`` / ``get_job``.
"""

from __future__ import annotations

import math
from datetime import datetime
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson
from fastapi import Response

from api_schemas.clouds import BBox, Cloud, CloudPart, CloudSummary, Diagnostics, PartOf
from api_schemas.jobs import Job, JobError, JobStatus
from api_schemas.params import AnalysisParams
from jobs import ids
from jobs.errors import ArtifactMissing, CloudNotFound, JobNotFound
from jobs.records import CloudRecord, JobRecord
from jobs.store import ArtifactStore

from .auth import Caller
from .errors import ResultNotReady, ResultUnavailable
from .state import AppState

if TYPE_CHECKING:
    from .library_cache import Snapshot

JSON = "application/json"


def visible(caller: Caller | None, tenant: str) -> bool:
    """May ``caller`` see a record of ``tenant``? (None: no request, unscoped.)"""
    return caller is None or caller.admin or caller.tenant == tenant


def scope_tenant(caller: Caller | None) -> str | None:
    """The tenant a listing reads (None: every tenant's, for an admin)."""
    if caller is None or caller.admin:
        return None
    return caller.tenant or "\x00none"  # NOBODY lists an index that cannot exist


def library_view(state: AppState) -> Snapshot:
    """The similarity library as the request's caller may see it: its tenant's rows."""
    return state.library.snapshot(state.redis).view(scope_tenant(state.caller))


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
        tenant=c.tenant,
        pinned=c.pinned,
        n_points_input=s.get("n_points_input"),
        n_points=s.get("n_points"),
        bbox=bbox,
        offset=s.get("offset"),
        spacing=s.get("spacing"),
        source=s.get("source"),
        eigenvalues=s.get("eigenvalues"),
        times=s.get("times"),
        diagnostics=diag,
        labels=labels or [],
        parts=[CloudPart.model_validate(p) for p in s["parts"]] if "parts" in s else None,
        part_of=PartOf(cloud_id=c.parent_id, index=c.part_index or 0) if c.parent_id else None,
        extra=s.get("extra", {}),
    )


def get_job(state: AppState, job_id: str) -> JobRecord:
    rec = state.records.get_job(job_id) if ids.is_valid(job_id, "job") else None
    if rec is None:
        raise JobNotFound(job_id)
    if not visible(state.caller, rec.tenant or ""):
        tenant = rec.tenant
        if tenant is None:  # a job made before tenants: its cloud's tenant decides
            cloud = state.records.get_cloud(rec.cloud_id)
            tenant = cloud.tenant if cloud is not None else None
        if tenant is None or not visible(state.caller, tenant):
            raise JobNotFound(job_id)
    return state.queue.reconcile(rec)


def get_cloud(state: AppState, cloud_id: str) -> tuple[CloudRecord, JobRecord]:
    rec = state.records.get_cloud(cloud_id) if ids.is_valid(cloud_id, "cld") else None
    if rec is None or not visible(state.caller, rec.tenant):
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
    parts = rec.summary.get("parts")
    if parts is not None:  # keep_parts=separate: the analyses are the parts'
        raise ResultUnavailable(
            f"Cloud {cloud_id!r} is a scan split into {len(parts)} part(s) "
            "(keep_parts=separate): its results are those of its parts, "
            + ", ".join(str(p["cloud_id"]) for p in parts)
            + "."
        )
    return rec


def json_response(body: Any) -> Response:
    """orjson straight to bytes: label arrays of 1e5 points would be slow through pydantic."""
    return Response(orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY), media_type=JSON)


def finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def cloud_offset(rec: CloudRecord) -> np.ndarray:
    """What to add to the analysed (centred) points for the client's coordinates."""
    return np.asarray((rec.summary or {}).get("offset", [0.0, 0.0, 0.0]), dtype=np.float64)


def open_artifact(store: ArtifactStore, cloud_id: str, name: str, what: str) -> np.ndarray:
    """A stored array of the shape analysis, or 409 saying why the cloud has none."""
    try:
        return store.open_array(cloud_id, name)
    except ArtifactMissing:
        raise no_artifact(cloud_id, what, unavailable_reason(store, cloud_id, name)) from None


def unavailable_reason(store: ArtifactStore, cloud_id: str, name: str) -> str | None:
    """Why the worker stored no ``name`` for this cloud (None: it did not say)."""
    from jobs.artifacts import Artifact, decode_unavailable

    try:
        blob = store.open_array(cloud_id, Artifact.UNAVAILABLE)
    except ArtifactMissing:
        return None
    return decode_unavailable(blob).get(str(name))


def no_artifact(cloud_id: str, what: str, reason: str | None = None) -> ResultUnavailable:
    if reason is not None:  # the worker could not compute it, and said why
        return ResultUnavailable(f"Cloud {cloud_id!r} has no {what}: {reason.rstrip('.')}.")
    return ResultUnavailable(
        f"Cloud {cloud_id!r} has no {what}: see extra.analysis.feature_warnings of "
        "the cloud (too large for it), or it was analysed before this server computed it."
    )


def library_row(state: AppState, snap: Snapshot, cloud_id: str) -> int:
    """The cloud's row in the library; 404 / 409 (not ready) / 409 (no descriptor)."""
    from hks.descriptors import DescriptorParams

    i = snap.index.get(cloud_id)
    if i is not None:
        return i
    ready_cloud(state, cloud_id)
    reason = unavailable_reason(state.store, cloud_id, "descriptor")
    if reason is not None:
        raise no_artifact(cloud_id, "global descriptor", reason)
    raise ResultUnavailable(
        f"Cloud {cloud_id!r} has no global descriptor: it needs at least "
        f"{DescriptorParams().n_eigenvalues + 1} eigenpairs (re-upload with more)."
    )
