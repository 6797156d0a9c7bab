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
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from rq import get_current_job
from rq.timeouts import JobTimeoutException

from api_schemas.jobs import FINAL_STAGE, JobStatus
from hks.errors import HKSError
from hks.normals import oriented_normals
from hks.pipeline import AnalysisResult, analyze_file
from hks.shape_analysis import analyse_shape
from jobs import telemetry
from jobs.artifacts import ANALYSIS_TASK, AnalysisSummary, Artifact, shape_analysis_arrays
from jobs.errors import CloudGone
from jobs.library import publish_descriptor
from jobs.log_config import set_log_context
from jobs.records import Records, now_iso, when_not_full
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
    try:
        t0 = time.perf_counter()
        result = analyze_file(
            str(ctx.store.input_path(cloud_id)), to_core(params), format=fmt, progress=progress
        )
        t1 = time.perf_counter()
        arrays = _arrays(result, keep_eigenvectors=ctx.store_eigenvectors)
        # one-ring and persistent maxima, segments, feature set, descriptor
        analysis = analyse_shape(result, arrays[Artifact.SIGNATURE])
        arrays.update(shape_analysis_arrays(analysis))
        t2 = time.perf_counter()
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
            "storing_s": time.perf_counter() - t2,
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

    if records.transition(
        job_id,
        JobStatus.SUCCEEDED,
        allowed=(JobStatus.RUNNING,),
        stage=FINAL_STAGE,
        progress="1",
        finished_at=now_iso(),
        cloud_id=cloud_id,
        cloud={"summary": _json(summary)},
    ):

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
