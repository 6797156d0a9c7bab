"""Jobs: status and cancellation."""

from __future__ import annotations

from fastapi import APIRouter

from api_schemas.jobs import Job

from ..errors import JobAlreadyEnded, responses
from ..state import State
from ..views import get_job, job_view

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])


@router.get("/{job_id}", response_model=Job, responses=responses(404))
def get_job_status(job_id: str, state: State) -> Job:
    return job_view(get_job(state, job_id))


@router.delete("/{job_id}", response_model=Job, responses=responses(404, 409))
def cancel_job(job_id: str, state: State) -> Job:
    """Cancel a queued or running job (a running work-horse is killed)."""
    job = get_job(state, job_id)
    if job.terminal or not state.queue.cancel(job):
        raise JobAlreadyEnded(job_id, get_job(state, job_id).status.value)
    return job_view(get_job(state, job_id))
