"""The split of a scan into parts (keep_parts=separate) against a real Redis and store:
a retried split finds the parts an earlier attempt made instead of making them twice."""

from __future__ import annotations

import numpy as np
from rq.job import Job as RQJob
from service_testkit import Env

from api_schemas.params import AnalysisParams as WireParams
from hks import AnalysisParams
from hks.pipeline import split_scan
from jobs import ids
from jobs.artifacts import ANALYSIS_TASK
from jobs.records import CloudRecord, Records, now_iso
from jobs.retention import Policies, TenantPolicy
from jobs.store import DirectoryStore
from synthetic import shapes
from worker.tasks import TaskContext, _make_parts, part_params

TENANT = "split-test"


def test_a_retried_split_finds_the_parts_it_made(env: Env) -> None:
    points = np.vstack(
        [shapes.sphere(1500, seed=61), shapes.cube(900, seed=62) + np.array([6.0, 0, 0])]
    )
    scan = split_scan(points, AnalysisParams(keep_parts="separate"))
    assert [p.shape[0] for p in scan.points] == [1500, 900]
    records = Records(env.redis)
    params = WireParams(keep_parts="separate", units="m", remove_support_plane=True)
    rec = CloudRecord(
        cloud_id=ids.new_cloud_id(),
        job_id=ids.new_job_id(),
        name=None,
        created_at=now_iso(),
        filename="two.ply",
        format="ply",
        size_bytes=100,
        sha256="0" * 64,
        params=params.model_dump(mode="json"),
        tenant=TENANT,
    )
    with env.redis.pipeline() as pipe:  # the scan's records, as an upload makes them
        records.add(rec, pipe)
        pipe.execute()
    # the scan's RQ job, as the worker sees it (not queued: no worker may take it here)
    rq_job = RQJob.create(
        ANALYSIS_TASK, id=rec.job_id, connection=env.redis, timeout=321, result_ttl=600
    )
    rq_job.retries_left = 1
    ctx = TaskContext(store=DirectoryStore(env.data_dir), policies=Policies(TenantPolicy()))
    first = _make_parts(ctx, records, rq_job, rec, scan)
    usage = records.usage(TENANT)
    again = _make_parts(ctx, records, rq_job, rec, scan)  # the retry of a crashed attempt
    assert again == first and records.usage(TENANT) == usage == (3, usage[1])
    assert [(p["cloud_id"], p["job_id"]) for p in first] == [
        ids.part_ids(rec.cloud_id, i) for i in (0, 1)
    ]
    for part, pts in zip(first, scan.points, strict=True):
        child = records.get_cloud(part["cloud_id"])
        assert child is not None and child.tenant == TENANT
        assert (child.parent_id, child.part_index) == (rec.cloud_id, part["index"])
        assert child.name == f"two.ply part {part['index'] + 1}"
        # prepared once: the part is analysed without the scan's preparation, in mm
        assert child.params == part_params(rec.params)
        assert child.params["keep_parts"] == "all" and child.params["units"] == "mm"
        assert child.params["remove_support_plane"] is False
        stored = np.load(ctx.store.input_path(part["cloud_id"]))
        assert np.array_equal(stored, pts)
        job = RQJob.fetch(part["job_id"], connection=env.redis)
        assert job.timeout == 321 and job.retries_left == 1
