"""Analysis jobs on RQ: enqueue, cancel, and reconcile a record with RQ's view.

The service enqueues by the task's dotted name (``TASK``, the contract's
``jobs.artifacts.ANALYSIS_TASK``, which the worker checks at start-up), so it
never imports the worker.  The job record (``records``) is what clients see; RQ's own job is
the delivery mechanism (queue, started registry, retries, timeouts).  Both are
created in one MULTI so that no reader can see one without the other.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from redis import Redis
from rq import Queue, Retry
from rq.command import send_stop_job_command
from rq.exceptions import InvalidJobOperation, NoSuchJobError
from rq.job import Job as RQJob
from rq.job import JobStatus as RQStatus

from api_schemas.jobs import JobStatus

from . import keys, telemetry
from .artifacts import ANALYSIS_TASK
from .records import CloudRecord, JobRecord, Records, now_iso

log = logging.getLogger(__name__)

#: dotted path of the job function, resolved by RQ inside the worker
TASK = ANALYSIS_TASK

_ACTIVE = (JobStatus.QUEUED, JobStatus.RUNNING)


@dataclass(frozen=True)
class QueuePolicy:
    """How analysis jobs are run: set by the service from its settings."""

    timeout_s: int
    retries: int
    #: keep RQ's own finished/failed job hashes this long; our record outlives them
    result_ttl_s: int = 24 * 3600


class JobQueue:
    def __init__(self, redis: Redis, records: Records, policy: QueuePolicy) -> None:
        self.redis = redis
        self.records = records
        self.policy = policy
        self.queue = Queue(keys.QUEUE, connection=redis)

    def submit(self, cloud: CloudRecord, fmt: str | None) -> None:
        """Create the cloud and job records and enqueue the job, atomically."""
        with self.redis.pipeline() as pipe:
            pipe.multi()  # explicit, so that RQ appends to our transaction
            self.records.add(cloud, pipe)
            self.queue.enqueue_call(
                func=TASK,
                args=(cloud.job_id, cloud.cloud_id, cloud.params, fmt),
                job_id=cloud.job_id,
                timeout=self.policy.timeout_s,
                retry=Retry(max=self.policy.retries) if self.policy.retries > 0 else None,
                result_ttl=self.policy.result_ttl_s,
                failure_ttl=self.policy.result_ttl_s,
                description=f"analyze {cloud.cloud_id}",
                pipeline=pipe,
            )
            pipe.execute()

    def depth(self) -> int:
        return self.queue.count

    def cancel(self, job: JobRecord) -> bool:
        """Cancel a queued or running job; False when it already ended."""
        if not self.records.transition(
            job.job_id, JobStatus.CANCELED, allowed=_ACTIVE, finished_at=now_iso()
        ):
            return False
        try:
            rq_job = RQJob.fetch(job.job_id, connection=self.redis)
        except NoSuchJobError:
            return True
        status = rq_job.get_status(refresh=False)
        try:
            if status == RQStatus.STARTED:
                # the worker kills the work-horse (a signal: works inside C code)
                send_stop_job_command(self.redis, job.job_id)
            elif status in (RQStatus.QUEUED, RQStatus.SCHEDULED, RQStatus.DEFERRED):
                rq_job.cancel()
        except InvalidJobOperation:
            # it moved on between our read and the command: the worker sees the
            # canceled record when it starts, and the result write is refused
            log.info("job %s changed state while being canceled", job.job_id)
        return True

    def reconcile(self, job: JobRecord) -> JobRecord:
        """Adopt RQ's verdict for a record still active whose RQ job has ended.

        The worker's failure hooks normally update the record themselves; this
        covers the cases they cannot (a hook that failed, an RQ job that
        expired), so that no job stays "running" for ever.  It writes what the
        hooks would (``record_failure``), so a race between the two is harmless.
        """
        if job.terminal:
            return job
        try:
            rq_job = RQJob.fetch(job.job_id, connection=self.redis)
            status = rq_job.get_status(refresh=False)
        except NoSuchJobError:
            record_failure(
                self.records,
                job.job_id,
                "job_lost",
                "the queue has no record of it any more",
                retrying=False,
            )
        else:
            if status == RQStatus.FAILED:
                result = rq_job.latest_result()
                code, detail = failure_reason(result.exc_string if result else None)
                record_failure(self.records, job.job_id, code, detail, retrying=False)
            elif status in (RQStatus.STOPPED, RQStatus.CANCELED):
                self.records.transition(
                    job.job_id, JobStatus.CANCELED, allowed=_ACTIVE, finished_at=now_iso()
                )
            else:
                return job
        return self.records.get_job(job.job_id) or job


def failure_reason(exc_string: str | None) -> tuple[str, str]:
    """``(code, detail)`` of a job RQ failed, from RQ's exception text."""
    text = (exc_string or "").strip()
    if "terminated unexpectedly" in text:  # the work-horse died (signal, OOM killer)
        return "worker_crashed", text.split("\n")[0].rstrip("; ")
    if "AbandonedJobError" in text:  # the whole worker died
        return "worker_lost", "the worker running it stopped responding"
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return "internal_error", (lines[-1][:500] if lines else "unknown error")


def record_failure(
    records: Records, job_id: str, code: str, detail: str, *, retrying: bool
) -> bool:
    """Record an attempt that failed outside the task: back to queued when RQ
    retries it (keeping the attempt's error), else failed with the reason."""
    rec = records.get_job(job_id)
    n = rec.attempts if rec else "?"
    telemetry.record_outcome(records.redis, None if retrying else JobStatus.FAILED.value, code)
    if retrying:
        log.warning("job %s attempt %s failed (%s), retrying", job_id, n, detail)
        return records.transition(
            job_id,
            JobStatus.QUEUED,
            allowed=_ACTIVE,
            stage=None,
            progress="0",
            error_code=code,
            error_detail=f"Attempt {n} failed: {detail}",
        )
    log.error("job %s failed after %s attempt(s): %s", job_id, n, detail)
    return records.transition(
        job_id,
        JobStatus.FAILED,
        allowed=_ACTIVE,
        error_code=code,
        error_detail=f"Failed after {n} attempt(s): {detail}",
        finished_at=now_iso(),
    )
