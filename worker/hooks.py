"""Keeping job records true when a job ends outside ``run_analysis``.

Three ways a job ends without the task function writing its record:

1. it raised an unexpected exception (a bug, MemoryError): RQ fails or
   retries it in the work-horse;
2. the work-horse was killed (SIGKILL from the OOM killer or a person, or the
   parent's hard timeout): the worker sees the exit status and fails or
   retries it;
3. the whole worker died: the job sits in RQ's StartedJobRegistry until its
   heartbeat expires, and the next maintenance pass of any worker raises
   ``AbandonedJobError`` for it and retries or fails it.

Cases 1 and 2 both go through ``Worker.handle_job_failure``, which
``AnalysisWorker`` extends; case 3 calls the worker's exception handlers,
where ``abandoned_job_handler`` is installed.  Either way the record goes back
to ``queued`` (with the attempt's error) while retries remain, else to
``failed`` with a reason; never left ``running``.
"""

from __future__ import annotations

import logging
from typing import Any

from rq import Worker
from rq.exceptions import AbandonedJobError
from rq.job import Job as RQJob
from rq.job import JobStatus as RQStatus

from api_schemas.jobs import JobStatus
from jobs.records import Records, now_iso

log = logging.getLogger(__name__)

_ACTIVE = (JobStatus.QUEUED, JobStatus.RUNNING)


def _reason(exc_string: str) -> tuple[str, str]:
    text = (exc_string or "").strip()
    if "terminated unexpectedly" in text:
        return "worker_crashed", text.rstrip("; ").split("\n")[0]
    last = text.splitlines()[-1] if text else "unknown error"
    return "internal_error", last[:500]


def record_outcome(records: Records, job: RQJob, code: str, detail: str) -> None:
    """Write what RQ decided for ``job`` (already persisted by RQ) to our record."""
    status = job.get_status(refresh=True)
    attempt = records.get_job(job.id)
    n = attempt.attempts if attempt else "?"
    if status in (RQStatus.QUEUED, RQStatus.SCHEDULED):
        log.warning("job %s attempt %s failed (%s), retrying", job.id, n, detail)
        records.transition(
            job.id,
            JobStatus.QUEUED,
            allowed=_ACTIVE,
            stage=None,
            progress="0",
            error_code=code,
            error_detail=f"Attempt {n} failed: {detail}",
        )
    elif status == RQStatus.STOPPED:
        records.transition(job.id, JobStatus.CANCELED, allowed=_ACTIVE, finished_at=now_iso())
    else:
        log.error("job %s failed after %s attempt(s): %s", job.id, n, detail)
        records.transition(
            job.id,
            JobStatus.FAILED,
            allowed=_ACTIVE,
            error_code=code,
            error_detail=f"Failed after {n} attempt(s): {detail}",
            finished_at=now_iso(),
        )


class AnalysisWorker(Worker):
    """An RQ worker that mirrors failures and retries into our job records."""

    def handle_job_failure(
        self,
        job: RQJob,
        queue: Any,
        started_job_registry: Any = None,
        exc_string: str = "",
        execution: Any = None,
    ) -> None:
        super().handle_job_failure(
            job,
            queue,
            started_job_registry=started_job_registry,
            exc_string=exc_string,
            execution=execution,
        )
        try:
            record_outcome(Records(self.connection), job, *_reason(exc_string))
        except Exception:  # never let bookkeeping crash the worker; reconcile() catches up
            log.exception("could not record the failure of job %s", job.id)


def abandoned_job_handler(
    job: RQJob, exc_type: type[BaseException], exc_value: BaseException, tb: Any
) -> bool:
    """RQ exception handler: only acts on jobs whose worker died (case 3)."""
    if isinstance(exc_type, type) and issubclass(exc_type, AbandonedJobError):
        records = Records(job.connection)
        rec = records.get_job(job.id)
        n = rec.attempts if rec else "?"
        detail = "the worker running it stopped responding"
        if job.retries_left and job.retries_left > 0:
            # RQ requeues it right after this handler returns
            log.warning("job %s abandoned by its worker (attempt %s), retrying", job.id, n)
            records.transition(
                job.id,
                JobStatus.QUEUED,
                allowed=_ACTIVE,
                stage=None,
                progress="0",
                error_code="worker_lost",
                error_detail=f"Attempt {n} failed: {detail}",
            )
        else:
            records.transition(
                job.id,
                JobStatus.FAILED,
                allowed=_ACTIVE,
                error_code="worker_lost",
                error_detail=f"Failed after {n} attempt(s): {detail}",
                finished_at=now_iso(),
            )
    return True  # let RQ's own handling go on
