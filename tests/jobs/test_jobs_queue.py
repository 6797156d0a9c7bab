"""The queue glue on its own Redis database (the session's workers listen on db 0)."""

from __future__ import annotations

import pytest
from redis import Redis
from rq.job import Job as RQJob
from rq.job import JobStatus as RQStatus

from api_schemas.jobs import JobStatus
from jobs import ids
from jobs.queue import JobQueue, QueuePolicy, failure_reason
from jobs.records import CloudRecord, Records, now_iso


@pytest.fixture()
def queue(env) -> JobQueue:
    redis = Redis.from_url(env.redis_url.rsplit("/", 1)[0] + "/1")
    redis.flushdb()
    return JobQueue(redis, Records(redis), QueuePolicy(timeout_s=60, retries=1))


def _submit(queue: JobQueue) -> CloudRecord:
    c = CloudRecord(
        cloud_id=ids.new_cloud_id(),
        job_id=ids.new_job_id(),
        name=None,
        created_at=now_iso(),
        filename=None,
        format="ply",
        size_bytes=1,
        sha256="0",
        params={"n_eigenpairs": 10},
    )
    queue.submit(c, "ply")
    return c


def test_submit_creates_record_and_rq_job_together(queue: JobQueue) -> None:
    c = _submit(queue)
    rq_job = RQJob.fetch(c.job_id, connection=queue.redis)
    assert rq_job.func_name == "worker.tasks.run_analysis"
    assert rq_job.args == (c.job_id, c.cloud_id, {"n_eigenpairs": 10}, "ply")
    assert rq_job.timeout == 60 and rq_job.retries_left == 1
    assert queue.records.get_job(c.job_id).status == JobStatus.QUEUED
    assert queue.depth() == 1


def test_cancel_a_queued_job(queue: JobQueue) -> None:
    c = _submit(queue)
    assert queue.cancel(queue.records.get_job(c.job_id))
    assert queue.records.get_job(c.job_id).status == JobStatus.CANCELED
    assert RQJob.fetch(c.job_id, connection=queue.redis).get_status() == RQStatus.CANCELED
    assert queue.depth() == 0
    assert not queue.cancel(queue.records.get_job(c.job_id))  # already ended


def test_reconcile_fails_a_job_rq_has_lost(queue: JobQueue) -> None:
    c = _submit(queue)
    RQJob.fetch(c.job_id, connection=queue.redis).delete()
    job = queue.reconcile(queue.records.get_job(c.job_id))
    assert job.status == JobStatus.FAILED and job.error_code == "job_lost"
    assert job.finished_at


def test_reconcile_leaves_a_healthy_job_alone(queue: JobQueue) -> None:
    c = _submit(queue)
    assert queue.reconcile(queue.records.get_job(c.job_id)).status == JobStatus.QUEUED


@pytest.mark.parametrize(
    ("text", "code"),
    [
        ("Work-horse terminated unexpectedly; waitpid returned 9 (signal 9); ", "worker_crashed"),
        ("Moved to FailedJobRegistry, due to AbandonedJobError, at 2026-01-01", "worker_lost"),
        ("Traceback (most recent call last):\n  ...\nMemoryError: boom", "internal_error"),
        (None, "internal_error"),
    ],
)
def test_failure_reasons(text, code) -> None:
    got, detail = failure_reason(text)
    assert got == code and detail
