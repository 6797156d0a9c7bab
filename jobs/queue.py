"""Analysis jobs on RQ: enqueue, cancel, and reconcile a record with RQ's view.

The service enqueues by the task's dotted name (``TASK``), so it never imports
the worker.  The job record (``records``) is what clients see; RQ's own job is
the delivery mechanism (queue, started registry, retries, timeouts).  Both are
created in one MULTI so that no reader can see one without the other.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from redis import Redis
from rq import Queue, Retry
from rq.command import send_stop_job_command
from rq.exceptions import InvalidJobOperation, NoSuchJobError
from rq.job import Job as RQJob
from rq.job import JobStatus as RQStatus

from api_schemas.jobs import JobStatus

from . import keys
from .records import CloudRecord, JobRecord, Records, now_iso

log = logging.getLogger(__name__)

#: dotted path of the job function, resolved by RQ inside the worker
TASK = "worker.tasks.run_analysis"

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
        expired), so that no job stays "running" for ever.
        """
        if job.terminal:
            return job
        try:
            rq_job = RQJob.fetch(job.job_id, connection=self.redis)
            status = rq_job.get_status(refresh=False)
        except NoSuchJobError:
            rq_job, status = None, None
        fields: dict[str, Any]
        if status is None:
            fields = {
                "error_code": "job_lost",
                "error_detail": "The queue has no record of this job any more.",
            }
            to = JobStatus.FAILED
        elif status == RQStatus.FAILED:
            assert rq_job is not None
            result = rq_job.latest_result()
            reason = _last_line(result.exc_string if result else None) or "the job failed"
            fields = {"error_code": "worker_error", "error_detail": reason}
            to = JobStatus.FAILED
        elif status in (RQStatus.STOPPED, RQStatus.CANCELED):
            fields, to = {}, JobStatus.CANCELED
        else:
            return job
        self.records.transition(job.job_id, to, allowed=_ACTIVE, finished_at=now_iso(), **fields)
        return self.records.get_job(job.job_id) or job


def _last_line(text: str | None) -> str | None:
    if not text:
        return None
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1][:500] if lines else None
