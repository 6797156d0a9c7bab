"""Worker settings, read from the environment by ``worker.main`` only."""

from __future__ import annotations

from pydantic import Field

from jobs.settings import CommonSettings


class WorkerSettings(CommonSettings):
    WORKERS: int = Field(
        default=1, ge=1, le=256, description="Worker processes in this supervisor."
    )
    WORKER_THREADS: int | None = Field(
        default=None,
        ge=1,
        description="BLAS/OpenMP/numba threads per job; default cores // WORKERS.",
    )
    WORKER_MAINTENANCE_S: int = Field(
        default=60, ge=1, description="How often a worker looks for jobs abandoned by dead workers."
    )
    WORKER_MONITOR_S: int = Field(
        default=10, ge=1, description="Heartbeat interval of a worker watching its work-horse."
    )
    WORKER_HEARTBEAT_SLACK_S: int = Field(
        default=60,
        ge=2,
        description="A job whose worker sent no heartbeat for monitor + slack seconds is "
        "abandoned (retried or failed by another worker).",
    )
    # 12 GiB: the scale target (docs/performance.md) — a 10^6-point analysis peaks
    # at ~5.5 GB resident, and address space runs ahead of resident memory
    WORKER_MEMORY_LIMIT_MB: int = Field(
        default=12288,
        ge=0,
        description="Address space one job may add (RLIMIT_AS in the work-horse; 0: no cap).",
    )
    SWEEP_GRACE_S: float = Field(
        default=600.0,
        ge=0,
        description="Age before the sweeper removes an orphaned cloud directory or staging.",
    )
    STORE_EIGENVECTORS: bool = Field(
        default=True,
        description="Keep the (n, k) eigenvectors (for later analyses); else drop them.",
    )
