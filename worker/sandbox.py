"""Limits of the forked work-horse that parses and analyses one upload.

The API process only sniffs an upload's first bytes; the full parse happens
here, in the work-horse RQ forks for each job, so a hostile file can at worst
take down one work-horse (which RQ sees, and retries or fails the job), never
the API or the worker that supervises it.

* **Memory**: ``RLIMIT_AS`` set in the work-horse only (after the fork: the
  worker and the supervisor keep no limit).  The limit is the address space
  the horse already has at the start (the numerical stack, mapped once by the
  supervisor, is several GiB of *virtual* memory, most of it never touched)
  plus ``WORKER_MEMORY_LIMIT_MB``.  An allocation above it raises
  ``MemoryError`` in numpy/scipy (pybind11 maps ``std::bad_alloc`` from Open3D
  to it too), which the task turns into a ``failed`` job with code
  ``memory_limit``, not retried: the same input would need the same memory.
  Native code that aborts instead of raising kills the horse: a
  ``worker_crashed`` failure after the bounded retries.
* **Time**: RQ's job timeout (``JOB_TIMEOUT_S``) raises ``JobTimeoutException``
  inside the horse (``failed``, code ``timeout``); if a C call does not return
  to Python in time, the worker kills the horse ``timeout + 60`` s after its
  start (RQ's monitor), which counts as a crash.
* **Before allocating**: the core's readers check declared element counts
  against the file size (a 100-byte PLY cannot claim 10^9 vertices) and against
  ``max_points``.
"""

from __future__ import annotations

import logging
import resource

log = logging.getLogger(__name__)


def address_space_bytes() -> int:
    """Virtual size of this process now (VmSize), 0 if unknown."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmSize:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def limit_memory(budget_mb: int | None) -> int | None:
    """Cap this process's address space at its current size + ``budget_mb``.

    Returns the limit in bytes (None when no limit was set).  Call it in the
    forked work-horse only: the limit is inherited by children and cannot be
    raised again by an unprivileged process.
    """
    if not budget_mb or budget_mb <= 0:
        return None
    base = address_space_bytes()
    if base == 0:
        log.warning("cannot read VmSize: no memory limit for this job")
        return None
    limit = base + budget_mb * 2**20
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    if soft != resource.RLIM_INFINITY and soft <= limit:
        return soft  # already at least as tight
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    return limit


def memory_error_detail(budget_mb: int) -> str:
    return (
        f"The analysis needed more memory than the per-job limit ({budget_mb} MiB); "
        "send fewer points (or set params.max_points / voxel_size) or raise "
        "WORKER_MEMORY_LIMIT_MB."
    )
