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
import time
from typing import Any

from rq import Worker
from rq.exceptions import AbandonedJobError
from rq.job import Job as RQJob
from rq.job import JobStatus as RQStatus

from api_schemas.jobs import JobStatus
from jobs.errors import redis_full
from jobs.queue import failure_reason, record_failure
from jobs.records import Records, now_iso
from jobs.retention import Policies, maintain

log = logging.getLogger(__name__)


class JobOutcomeLogFilter(logging.Filter):
    """RQ logs "Job OK" for every job function that returned, and ours returns after
    recording a failed analysis (bad input is a result, not a crash): name the outcome
    instead, so "job ... failed: invalid_cloud" is not followed by "Job OK"."""

    def filter(self, record: logging.LogRecord) -> bool:
        args = record.args
        if isinstance(args, tuple) and len(args) == 4 and "Job OK" in str(args[2]):
            from .tasks import OUTCOMES

            outcome = OUTCOMES.pop(str(args[3]), JobStatus.SUCCEEDED.value)
            if outcome != JobStatus.SUCCEEDED.value:
                record.msg = "Worker %s: %s: job ended %s (%s)"
                record.args = (args[0], args[1], outcome, args[3])
        return True


logging.getLogger("rq.worker").addFilter(JobOutcomeLogFilter())


class AnalysisWorker(Worker):
    """An RQ worker that mirrors failures and retries into our job records.

    ``heartbeat_slack_s`` replaces RQ's fixed 60 s of slack after each
    heartbeat before a job counts as abandoned (the time a dead worker's job
    waits before another worker retries it).
    """

    heartbeat_slack_s = 60
    #: set by worker.main: what the maintenance pass applies (jobs/retention.py)
    store: Any = None
    policies: Policies | None = None
    sweep_grace_s: float = 600.0

    #: how long the worker's own writes wait for a full Redis (records.Records.oom_wait_s)
    oom_wait_s: float = 600.0
    #: above this fraction of maxmemory a worker takes no new job (it would not be
    #: able to record it): the jobs already running get the memory that is left
    full_fraction: float = 0.98

    def _redis_full_now(self) -> bool:
        try:
            info = self.connection.info("memory")
        except Exception:
            return False  # unreachable Redis: RQ's own dequeue handles it
        limit = int(info.get("maxmemory") or 0)
        return bool(limit) and int(info["used_memory"]) >= self.full_fraction * limit

    def dequeue_job_and_maintain_ttl(self, timeout: Any, max_idle_time: Any = None) -> Any:
        """RQ's dequeue, but none while Redis is full.

        A job taken from the queue when Redis refuses writes cannot be marked
        started: RQ's heartbeat fails and the worker dies with the job in its
        intermediate queue (RQ gives it back only a minute later, as a failed
        attempt).  So wait, keeping up the maintenance pass (retention frees
        memory), until Redis accepts writes again."""
        pause, warned = 1.0, False
        while self._redis_full_now():
            if not warned:
                log.warning("redis is full: worker %s takes no job until it is not", self.name)
                warned = True
            if self.should_run_maintenance_tasks:
                self.run_maintenance_tasks()
            time.sleep(pause)
            pause = min(pause * 2, 10.0)
        return super().dequeue_job_and_maintain_ttl(timeout, max_idle_time)

    def heartbeat(self, timeout: int | None = None, pipeline: Any = None) -> None:
        """RQ's heartbeat, waiting out a full Redis instead of killing the worker
        (which would abandon its job)."""
        deadline = time.monotonic() + self.oom_wait_s
        pause = 0.5
        while True:
            try:
                super().heartbeat(timeout, pipeline)
                return
            except Exception as e:
                if pipeline is not None or not redis_full(e) or time.monotonic() > deadline:
                    raise
                log.warning("redis is full: worker %s waits to send its heartbeat", self.name)
                time.sleep(pause)
                pause = min(pause * 2, 5.0)

    def run_maintenance_tasks(self) -> None:
        """RQ's (abandoned jobs, registries), then retention, usage and the sweeper."""
        super().run_maintenance_tasks()
        if self.store is None or self.policies is None:
            return
        try:
            maintain(
                self.connection,
                self.store,
                self.policies,
                interval_s=float(self.maintenance_interval),
                grace_s=self.sweep_grace_s,
            )
        except Exception:  # never let housekeeping crash the worker; the next pass retries
            log.exception("maintenance pass (retention, sweeper) failed")

    def get_heartbeat_ttl(self, job: RQJob, working_time: float = 0.0) -> int:
        interval = float(self.job_monitoring_interval)
        if job.timeout and job.timeout > 0:
            interval = min(job.timeout - working_time, interval)
        return int(max(interval, 1)) + self.heartbeat_slack_s

    def subscribe(self) -> None:
        """RQ's subscribe, with the pub/sub thread waking every second, not every 60 s.

        redis-py 8's ``PubSubWorkerThread.stop()`` joins the thread, and after
        RQ's ``unsubscribe()`` the thread sits in a ``sleep_time`` wait for a
        subscription that will not come: a warm shutdown of an idle worker then
        hung for up to RQ's 60 s (seen in about one stop in six).
        """
        self.log.info("Worker %s: subscribing to channel %s", self.name, self.pubsub_channel_name)
        self.pubsub = self.connection.pubsub()
        self.pubsub.subscribe(**{self.pubsub_channel_name: self.handle_payload})
        self.pubsub_thread = self.pubsub.run_in_thread(  # type: ignore[assignment]
            sleep_time=1.0, daemon=True, exception_handler=self._pubsub_exception_handler
        )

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
        try:  # RQ has persisted its decision: mirror it
            records = Records(self.connection, oom_wait_s=self.oom_wait_s)
            status = job.get_status(refresh=True)
            if status == RQStatus.STOPPED:
                records.transition(
                    job.id,
                    JobStatus.CANCELED,
                    allowed=(JobStatus.QUEUED, JobStatus.RUNNING),
                    finished_at=now_iso(),
                )
            else:
                code, detail = failure_reason(exc_string)
                record_failure(
                    records,
                    job.id,
                    code,
                    detail,
                    retrying=status in (RQStatus.QUEUED, RQStatus.SCHEDULED),
                )
        except Exception:  # never let bookkeeping crash the worker; reconcile() catches up
            log.exception("could not record the failure of job %s", job.id)


def abandoned_job_handler(
    job: RQJob, exc_type: type[BaseException], exc_value: BaseException, tb: Any
) -> bool:
    """RQ exception handler: only acts on jobs whose worker died (case 3).

    Called by StartedJobRegistry.cleanup *before* RQ retries or fails the job,
    so the decision is read from ``retries_left`` as RQ will read it.
    """
    if isinstance(exc_type, type) and issubclass(exc_type, AbandonedJobError):
        code, detail = failure_reason("AbandonedJobError")
        record_failure(
            Records(job.connection, oom_wait_s=AnalysisWorker.oom_wait_s),
            job.id,
            code,
            detail,
            retrying=bool(job.retries_left and job.retries_left > 0),
        )
    return True  # let RQ's own handling go on
