"""Job records: the state machine holds under races; pagination by cursor."""

from __future__ import annotations

import pytest
from redis import Redis

from api_schemas.jobs import JobStatus
from jobs import ids, keys
from jobs.records import CloudRecord, Records, now_iso

Q, R, S, F, C = (
    JobStatus.QUEUED,
    JobStatus.RUNNING,
    JobStatus.SUCCEEDED,
    JobStatus.FAILED,
    JobStatus.CANCELED,
)


@pytest.fixture()
def records(env) -> Records:
    return Records(Redis.from_url(env.redis_url))


def _cloud(records: Records) -> CloudRecord:
    c = CloudRecord(
        cloud_id=ids.new_cloud_id(),
        job_id=ids.new_job_id(),
        name="t",
        created_at=now_iso(),
        filename="t.ply",
        format="ply",
        size_bytes=1,
        sha256="0",
        params={},
    )
    with records.redis.pipeline() as p:
        records.add(c, p)
        p.execute()
    return c


def test_transitions_only_from_allowed_states(records: Records) -> None:
    c = _cloud(records)
    assert records.get_job(c.job_id).status == Q
    assert records.transition(c.job_id, R, allowed=[Q], incr_attempts=True)
    assert records.get_job(c.job_id).attempts == 1
    assert records.set_progress(c.job_id, "laplacian", 0.25)
    assert records.transition(c.job_id, C, allowed=[Q, R])  # cancel wins
    assert not records.transition(c.job_id, S, allowed=[R])  # late success refused
    assert not records.set_progress(c.job_id, "storing", 0.95)  # no progress once ended
    job = records.get_job(c.job_id)
    assert job.status == C and job.progress == 0.25 and job.terminal


def test_success_writes_summary_atomically_and_only_if_allowed(records: Records) -> None:
    c = _cloud(records)
    records.transition(c.job_id, R, allowed=[Q])
    assert records.transition(
        c.job_id, S, allowed=[R], cloud_id=c.cloud_id, cloud={"summary": '{"n_points": 3}'}
    )
    assert records.get_cloud(c.cloud_id).summary == {"n_points": 3}
    other = _cloud(records)
    assert not records.transition(
        other.job_id, S, allowed=[R], cloud_id=other.cloud_id, cloud={"summary": '{"n_points": 3}'}
    )
    assert records.get_cloud(other.cloud_id).summary is None


def test_a_deleted_record_is_never_recreated(records: Records) -> None:
    c = _cloud(records)
    records.delete(c)
    assert not records.transition(c.job_id, R, allowed=[Q, R])
    assert not records.set_progress(c.job_id, "reading", 0.0)
    assert not records.redis.exists(keys.job(c.job_id), keys.cloud(c.cloud_id))


def test_nulls_round_trip(records: Records) -> None:
    c = _cloud(records)
    records.transition(c.job_id, F, allowed=[Q], error_code="x", error_detail="y")
    records.transition(c.job_id, None, allowed=[F], error_code=None)
    assert records.get_job(c.job_id).error_code is None


def test_pages_are_stable_under_inserts_and_deletes(records: Records) -> None:
    made = [_cloud(records) for _ in range(5)]
    first, cursor = records.page(2, None)
    assert cursor is not None and len(first) == 2
    records.delete(next(c for c in made if c.cloud_id == first[0]))
    _cloud(records)  # newer than everything: lands before the cursor, not after
    rest: list[str] = []
    while cursor:
        page, cursor = records.page(2, cursor)
        rest += page
    assert not set(first) & set(rest)
    assert all(x < first[-1] for x in rest)
