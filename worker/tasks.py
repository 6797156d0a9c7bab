"""The job function RQ runs in a forked work-horse: one analysis of one cloud.

State changes of the job record, in order:

* start: queued|running -> running, attempts + 1 (a canceled or deleted job is
  skipped here, before any work);
* each stage: stage and progress (only while running);
* success: the arrays are written to the store first, then the summary and
  ``succeeded`` in one atomic step, so "succeeded" always means "readable";
* bad input (``HKSError``) or our own timeout: ``failed`` with the error's
  code and detail, and the function *returns*: RQ must not retry a job that
  would fail the same way again;
* anything else propagates: RQ retries it (bounded) and ``worker.hooks``
  writes the outcome to the record, as it does when the work-horse is killed.

A scan uploaded with ``keep_parts="separate"`` is split instead of analysed
(:func:`_split_scan`): each part above the size becomes a cloud of its own
(ids derived from the scan's, ``jobs.ids.part_ids``), with its points as its
upload and its own job, queued here; then the scan's record succeeds with
the list of its parts.  The parts are made first and found again by a retry,
so a crash part way never makes a part twice nor loses one; a scan deleted or
canceled meanwhile takes the parts made for it away with it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from rq import get_current_job
from rq.timeouts import JobTimeoutException

from api_schemas.jobs import FINAL_STAGE, JobStatus
from api_schemas.params import AnalysisParams as WireParams
from hks.errors import HKSError
from hks.normals import oriented_normals
from hks.part_index import model_entry
from hks.pipeline import AnalysisResult, ScanParts, analyze_file, split_file
from hks.shape_analysis import ShapeAnalysis, analyse_shape
from jobs import ids, telemetry
from jobs.artifacts import ANALYSIS_TASK, AnalysisSummary, Artifact, shape_analysis_arrays
from jobs.errors import CloudGone
from jobs.library import publish_descriptor
from jobs.log_config import set_log_context
from jobs.queue import JobQueue, QueuePolicy
from jobs.records import CloudRecord, Records, now_iso, when_not_full
from jobs.retention import Policies
from jobs.store import ArtifactStore

from .params import to_core
from .sandbox import limit_memory, memory_error_detail

log = logging.getLogger(__name__)

# where our storing stage starts on the 0..1 progress scale (the pipeline
# reports its own stages, "features" included, before it returns)
_STORING_AT = 0.95

#: RQ job id -> what run_analysis returned, in this work-horse (read by the log filter)
OUTCOMES: dict[str, str] = {}


@dataclass(frozen=True)
class TaskContext:
    store: ArtifactStore
    store_eigenvectors: bool = True
    #: address space the work-horse may add to what it has at the start (None: no cap)
    memory_limit_mb: int | None = None
    #: how long the job's record writes wait for a full Redis to accept them
    oom_wait_s: float = 600.0
    #: the tenants' quotas, which the parts of a split scan count against
    policies: Policies | None = None


_context: TaskContext | None = None


def install_context(ctx: TaskContext) -> None:
    """Called by ``worker.main`` before it starts working (forked horses inherit it)."""
    global _context
    _context = ctx


def _ctx() -> TaskContext:
    if _context is None:
        raise RuntimeError("worker.tasks used outside worker.main: install_context() first")
    return _context


def run_analysis(job_id: str, cloud_id: str, params: dict[str, Any], fmt: str | None) -> str:
    """Analyse the uploaded file of ``cloud_id``; returns the final status.

    RQ calls it by the path ``jobs.artifacts.ANALYSIS_TASK`` (checked by
    :func:`check_task_path`); what it stores is ``jobs.artifacts``' contract."""
    outcome = _run_analysis(job_id, cloud_id, params, fmt)
    rq_job = get_current_job()
    if rq_job is not None:  # for RQ's "Job OK" line (worker.hooks.JobOutcomeLogFilter)
        OUTCOMES[rq_job.id] = outcome
    return outcome


def _run_analysis(job_id: str, cloud_id: str, params: dict[str, Any], fmt: str | None) -> str:
    ctx = _ctx()
    rq_job = get_current_job()
    assert rq_job is not None, "run_analysis runs inside an RQ job"
    # a full Redis (noeviction) refuses writes: the job waits to record its state
    # rather than fail or stay "running" (the API refuses new uploads meanwhile)
    records = Records(rq_job.connection, oom_wait_s=ctx.oom_wait_s)
    set_log_context(job_id=job_id, cloud_id=cloud_id)  # this work-horse runs this job only
    clock = telemetry.StageClock()
    worker = os.environ.get("RQ_WORKER_ID", "")
    if not records.transition(
        job_id,
        JobStatus.RUNNING,
        allowed=(JobStatus.QUEUED, JobStatus.RUNNING),
        incr_attempts=True,
        stage="reading",
        progress="0",
        started_at=now_iso(),
        worker=worker,
        pid=os.getpid(),  # the work-horse, for operators (and the crash tests)
        error_code=None,
        error_detail=None,
    ):
        log.info("job %s is no longer queued (canceled or deleted): skipped", job_id)
        return "skipped"

    def progress(stage: str, fraction: float) -> None:
        clock.enter(stage)
        records.set_progress(job_id, stage, fraction)

    # this process is the forked work-horse: the cap binds this job only
    limit_memory(ctx.memory_limit_mb)
    if params.get("keep_parts") == "separate":
        split = _split_scan(ctx, records, rq_job, job_id, cloud_id, params, fmt, progress)
        if split is not None:  # None: a mesh, one part, analysed as it is
            return split
    try:
        t0 = time.perf_counter()
        result = analyze_file(
            str(ctx.store.input_path(cloud_id)), to_core(params), format=fmt, progress=progress
        )
        t1 = time.perf_counter()
        arrays = _arrays(result, keep_eigenvectors=ctx.store_eigenvectors)
        # one-ring and persistent maxima, segments, feature set, descriptor
        analysis = analyse_shape(result, arrays[Artifact.SIGNATURE])
        t2 = time.perf_counter()
        # partial matching's index entry, made here once rather than by every API
        # process on its first partial query (0.02-0.27 s a cloud: 67-525 s for 1,000)
        analysis = _part_index(analysis, arrays)
        arrays.update(shape_analysis_arrays(analysis))
        t3 = time.perf_counter()
        progress("storing", _STORING_AT)
        try:
            ctx.store.write_results(cloud_id, arrays)
        except CloudGone:
            # deleted while we computed or stored: the store wrote nothing back
            log.info("cloud %s was deleted while its results were stored: discarded", cloud_id)
            return "discarded"
        # where the job's time went, beside the pipeline's own stage timings
        timings = {
            "pipeline_s": t1 - t0,
            "features_s": t2 - t1,
            "part_index_s": t3 - t2,
            "storing_s": time.perf_counter() - t3,
        }
        summary = _summary(result, arrays, timings)
        summary["extra"][AnalysisSummary.KEY] = AnalysisSummary.of_analysis(analysis).as_dict()
        # what the results add to the tenant's storage (its quota; jobs/retention.py)
        summary["stored_bytes"] = int(sum(a.nbytes for a in arrays.values()))
    except HKSError as e:
        return _fail(records, job_id, e.code, e.detail)
    except JobTimeoutException as e:
        return _fail(records, job_id, "timeout", f"The analysis exceeded its time limit ({e}).")
    except MemoryError:
        # not retried: the same input needs the same memory again
        detail = memory_error_detail(ctx.memory_limit_mb or 0)
        return _fail(records, job_id, "memory_limit", detail)

    if _mark_succeeded(records, job_id, cloud_id, summary):

        def publish() -> None:  # all of it again if Redis was full part way
            rec = records.get_cloud(cloud_id)
            if rec is not None:  # (a delete racing this is settled by the recount of usage)
                records.add_usage(rec.tenant, nbytes=summary["stored_bytes"])
            if analysis.descriptor is not None:  # into the similarity library (if not deleted)
                publish_descriptor(
                    rq_job.connection,
                    cloud_id,
                    rec.name if rec else None,
                    analysis.descriptor.as_dict(),
                    rec.tenant if rec else None,
                )
            telemetry.record_stages(rq_job.connection, clock.durations())
            telemetry.record_outcome(rq_job.connection, JobStatus.SUCCEEDED.value)

        when_not_full(publish, ctx.oom_wait_s)
        return JobStatus.SUCCEEDED.value
    # canceled while we computed, or the cloud was deleted: in the latter case
    # nothing may stay behind on disk
    if records.get_cloud(cloud_id) is None:
        ctx.store.delete(cloud_id)
    return "discarded"


def _split_scan(
    ctx: TaskContext,
    records: Records,
    rq_job: Any,
    job_id: str,
    cloud_id: str,
    params: dict[str, Any],
    fmt: str | None,
    progress: Any,
) -> str | None:
    """Split the scan into parts, make each a cloud with its job, and succeed the
    scan's job with the list of them; None when the upload is a mesh (one part)."""
    progress("cleaning", 0.03)
    try:
        scan = split_file(str(ctx.store.input_path(cloud_id)), to_core(params), format=fmt)
    except HKSError as e:
        return _fail(records, job_id, e.code, e.detail)
    except JobTimeoutException as e:
        return _fail(records, job_id, "timeout", f"The analysis exceeded its time limit ({e}).")
    except MemoryError:
        return _fail(records, job_id, "memory_limit", memory_error_detail(ctx.memory_limit_mb or 0))
    if scan is None:
        return None
    rec = records.get_cloud(cloud_id)
    if rec is None:  # deleted while we split
        ctx.store.delete(cloud_id)
        return "discarded"
    progress("storing", _STORING_AT)
    quota = _parts_over_quota(ctx, records, rec, scan)
    if quota is not None:
        return _fail(records, job_id, "quota_exceeded", quota)
    parts = _make_parts(ctx, records, rq_job, rec, scan)
    summary = _split_summary(scan, parts)
    if _mark_succeeded(records, job_id, cloud_id, summary):
        telemetry.record_outcome(rq_job.connection, JobStatus.SUCCEEDED.value)
        return JobStatus.SUCCEEDED.value
    # canceled or deleted meanwhile: the parts made for it go with it
    queue = queue_of(rq_job, records)
    for part in parts:
        child = records.get_cloud(part["cloud_id"])
        child_job = records.get_job(part["job_id"])
        if child_job is not None and not child_job.terminal:
            queue.cancel(child_job)
        if child is not None:
            records.delete(child)
        ctx.store.delete(part["cloud_id"])
    if records.get_cloud(cloud_id) is None:
        ctx.store.delete(cloud_id)
    return "discarded"


def _mark_succeeded(records: Records, job_id: str, cloud_id: str, summary: dict[str, Any]) -> bool:
    """Move a running job to succeeded with its cloud's summary; False when it is no
    longer running (canceled, or its cloud deleted, while the worker computed)."""
    return records.transition(
        job_id,
        JobStatus.SUCCEEDED,
        allowed=(JobStatus.RUNNING,),
        stage=FINAL_STAGE,
        progress="1",
        finished_at=now_iso(),
        cloud_id=cloud_id,
        cloud={"summary": _json(summary)},
    )


def queue_of(rq_job: Any, records: Records) -> JobQueue:
    """The queue the parts' jobs go to, with the scan job's own time limit and retries."""
    rec = records.get_job(rq_job.id)
    attempts = rec.attempts if rec is not None else 1
    retries = int(rq_job.retries_left or 0) + max(0, attempts - 1)
    policy = QueuePolicy(
        timeout_s=int(rq_job.timeout or 3600),
        retries=retries,
        result_ttl_s=int(rq_job.result_ttl or 24 * 3600),
    )
    return JobQueue(rq_job.connection, records, policy)


def part_params(params: dict[str, Any]) -> dict[str, Any]:
    """A part's analysis parameters: the scan's, less the preparation the split did
    (support plane, outliers, thinning, units: its points are prepared, in millimetres
    when the scan declared units) and less the split itself."""
    wire = WireParams.model_validate(params)
    return wire.model_copy(
        update={
            "keep_parts": "all",
            "remove_support_plane": False,
            "remove_outliers": False,
            "voxel_size": None,
            "units": "mm" if wire.units is not None else None,
        }
    ).model_dump(mode="json")


def _npy_bytes(points: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(points, dtype=np.float64), allow_pickle=False)
    return buf.getvalue()


def _parts_over_quota(
    ctx: TaskContext, records: Records, rec: CloudRecord, scan: ScanParts
) -> str | None:
    """Why the parts not made yet would take the tenant over its quota, or None."""
    if ctx.policies is None:
        return None
    pol = ctx.policies.of(rec.tenant)
    new = [
        i
        for i in range(len(scan.points))
        if records.get_cloud(ids.part_ids(rec.cloud_id, i)[0]) is None
    ]
    clouds, nbytes = records.usage(rec.tenant)
    adding = sum(len(_npy_bytes(scan.points[i])) for i in new)
    if pol.max_clouds and clouds + len(new) > pol.max_clouds:
        return (
            f"The scan has {len(scan.points)} parts: {len(new)} more clouds would take tenant "
            f"{rec.tenant!r} over its quota of {pol.max_clouds} clouds (it stores {clouds})."
        )
    if pol.max_bytes and nbytes + adding > pol.max_bytes:
        return (
            f"The scan's {len(scan.points)} parts ({adding} bytes) would take tenant "
            f"{rec.tenant!r} over its quota of {pol.max_bytes} bytes (it stores {nbytes})."
        )
    return None


def _make_parts(
    ctx: TaskContext, records: Records, rq_job: Any, rec: CloudRecord, scan: ScanParts
) -> list[dict[str, Any]]:
    """Each part as a cloud (its points the upload) with its job queued; the parts an
    earlier attempt made are found, not made again."""
    queue = queue_of(rq_job, records)
    params = part_params(rec.params)
    base = rec.name or rec.filename or rec.cloud_id
    parts: list[dict[str, Any]] = []
    for i, pts in enumerate(scan.points):
        part_id, part_job = ids.part_ids(rec.cloud_id, i)
        parts.append(
            {"cloud_id": part_id, "job_id": part_job, "index": i, "n_points": int(pts.shape[0])}
        )
        if records.get_cloud(part_id) is not None:
            continue
        data = _npy_bytes(pts)
        child = CloudRecord(
            cloud_id=part_id,
            job_id=part_job,
            name=f"{base} part {i + 1}"[:200],
            created_at=now_iso(),
            filename=None,
            format="npy",
            size_bytes=len(data),
            sha256=hashlib.sha256(data).hexdigest(),
            params=params,
            tenant=rec.tenant,
            parent_id=rec.cloud_id,
            part_index=i,
        )
        path = ctx.store.new_upload_path()
        try:
            with open(path, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            ctx.store.adopt_upload(part_id, path, "npy")
            queue.submit(child, "npy")
        except BaseException:
            path.unlink(missing_ok=True)
            ctx.store.delete(part_id)
            raise
    return parts


def _split_summary(scan: ScanParts, parts: list[dict[str, Any]]) -> dict[str, Any]:
    """The scan's summary: what its preparation and the split did, and its parts."""
    every = np.vstack(scan.points)
    return {
        "n_points_input": int(scan.n_input),
        "n_points": int(every.shape[0]),
        "bbox": {"min": every.min(axis=0).tolist(), "max": every.max(axis=0).tolist()},
        "spacing": scan.spacing,
        "source": "points",
        "diagnostics": {
            "preparation": scan.preparation,
            "parts": scan.split.as_dict(),
            "warnings": scan.warnings,
        },
        "parts": parts,
        "extra": {},
        "stored_bytes": 0,
    }


def check_task_path() -> None:
    """Refuse to work if the service would enqueue a path that is not this function."""
    here = f"{run_analysis.__module__}.{run_analysis.__qualname__}"
    if here != ANALYSIS_TASK:
        raise RuntimeError(
            f"jobs.artifacts.ANALYSIS_TASK is {ANALYSIS_TASK!r}, the task is {here!r}"
        )


def _fail(records: Records, job_id: str, code: str, detail: str) -> str:
    log.warning("job %s failed: %s: %s", job_id, code, detail)
    telemetry.record_outcome(records.redis, JobStatus.FAILED.value, code)
    records.transition(
        job_id,
        JobStatus.FAILED,
        allowed=(JobStatus.RUNNING,),
        error_code=code,
        error_detail=detail,
        finished_at=now_iso(),
    )
    return JobStatus.FAILED.value


def _arrays(r: AnalysisResult, *, keep_eigenvectors: bool) -> dict[str, np.ndarray]:
    # Fortran order: each scale a contiguous column, for the store's readers and
    # for the maxima below (gathers from a contiguous column run ~2x faster)
    sig = np.asfortranarray(r.signature, dtype=np.float64)
    arrays: dict[str, np.ndarray] = {
        Artifact.POINTS: np.ascontiguousarray(r.cloud.points, dtype=np.float64),
        Artifact.INPUT_INDEX: np.asarray(r.cloud.input_index, dtype=np.int64),
        Artifact.INPUT_MAP: np.asarray(
            r.input_map if r.input_map is not None else r.cloud.input_index, dtype=np.int64
        ),
        Artifact.EIGENVALUES: np.asarray(r.eigenvalues, dtype=np.float64),
        Artifact.MASS: np.asarray(r.mass, dtype=np.float64),
        Artifact.TIMES: np.asarray(r.times, dtype=np.float64),
        Artifact.SIGNATURE: sig,
        Artifact.NEIGHBORS: np.asarray(r.neighbors, dtype=np.int64),
        **_normals(r.cloud.points),
    }
    if keep_eigenvectors:
        arrays[Artifact.EIGENVECTORS] = np.asarray(r.eigenvectors, dtype=np.float64)
    if r.faces is not None:  # a mesh upload: compare's exact reference surface
        arrays[Artifact.MESH_FACES] = np.asarray(r.faces, dtype=np.int64)
    return arrays


def _part_index(analysis: ShapeAnalysis, arrays: dict[str, np.ndarray]) -> ShapeAnalysis:
    """Store the cloud's part-index entry (``Artifact.PART_INDEX``) in ``arrays``; a
    cloud without one (no feature set, or Open3D refused it) still succeeds: the
    result is ``unavailable`` with its reason."""
    reason: str | None = None
    if analysis.feature_set is None:
        reason = "no feature set: " + analysis.unavailable.get("feature_set", "not computed")
    else:
        try:
            # over the points as stored: the entry the API would make from them
            entry = model_entry(analysis.feature_set, arrays[Artifact.POINTS])
            arrays[Artifact.PART_INDEX] = entry.as_record()
        except (HKSError, ValueError, RuntimeError) as e:  # Open3D raises RuntimeError
            reason = f"index entry failed: {getattr(e, 'detail', None) or e}"
    if reason is None:
        return analysis
    log.warning("no part-index entry: %s", reason)
    return replace(analysis, unavailable={**analysis.unavailable, "part_index": reason})


def _normals(points: np.ndarray) -> dict[str, np.ndarray]:
    """Oriented normals, for shading pictures and signing deviations from this cloud
    as a reference; a cloud without them still succeeds (pictures shade by depth)."""
    try:
        return {Artifact.NORMALS: oriented_normals(points).astype(np.float32)}
    except HKSError as e:
        log.warning("no normals: %s", e.detail)
        return {}


def _summary(
    r: AnalysisResult, arrays: dict[str, np.ndarray], timings: dict[str, float]
) -> dict[str, Any]:
    offset = np.asarray(r.cloud.offset, dtype=np.float64)
    pts = r.cloud.points
    counts = np.diff(arrays[Artifact.ONE_RING_OFFSETS])
    return {
        "n_points_input": int(r.cloud.n_input),
        "n_points": int(pts.shape[0]),
        "bbox": {
            "min": (pts.min(axis=0) + offset).tolist(),
            "max": (pts.max(axis=0) + offset).tolist(),
        },
        "offset": offset.tolist(),
        "spacing": r.diagnostics.get("spacing"),
        "source": r.diagnostics.get("source", "points"),
        "eigenvalues": np.asarray(r.eigenvalues).tolist(),
        "times": np.asarray(r.times).tolist(),
        "diagnostics": r.diagnostics,
        "extra": {
            "one_ring_maxima_per_scale": counts.tolist(),
            "eigenvectors_stored": Artifact.EIGENVECTORS in arrays,
            "worker_timings": timings,
        },
    }


def _json(obj: Any) -> str:
    # diagnostics come from the core and may hold numpy scalars
    return json.dumps(obj, default=lambda o: o.item() if hasattr(o, "item") else str(o))
