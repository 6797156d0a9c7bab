"""``python -m worker.main``: a supervisor of N RQ workers.

Process tree::

    supervisor (this process)        restarts a worker that dies; forwards stop signals
    └── worker i (RQ AnalysisWorker) claims a job, watches its work-horse, heartbeats
        └── work-horse (forked per job) runs worker.tasks.run_analysis

Threads: N workers on C cores each get ``C // N`` BLAS/OpenMP/numba threads
(``WORKER_THREADS`` overrides), set in the environment *before* numpy is
imported, since OpenBLAS and OpenMP size their pools once, at load.  Without
this, N workers would each start C threads and fight over the cores.

The supervisor imports the numerical stack once, before forking, so that each
work-horse starts with numpy/scipy/numba/Open3D already loaded (a fork per job
would otherwise pay seconds of imports every time).  No numerics run in the
supervisor or the workers themselves: OpenMP runtimes are not fork-safe once
their thread pools exist.

Stopping: SIGINT/SIGTERM asks every worker for a warm shutdown (finish the
current job, take no more); after ``--grace`` seconds a second signal makes it
cold (the work-horse is killed and the job goes back to the queue through RQ's
abandoned-job handling).

A stop signal is never lost to a start-up: the supervisor holds SIGINT/SIGTERM
blocked from its first line (the imports of the numerical stack take seconds)
until its handler is installed, and a signal that came meanwhile stops it
before it starts any worker (it used to die of the default action, exit -15,
when a stop came during those seconds).  Each worker is forked with them
blocked too, and unblocks them once it has dropped the supervisor's handler:
a stop forwarded to a worker that is still starting ends it, rather than
running the supervisor's handler in the child and being forgotten.
"""

from __future__ import annotations

import signal

#: the signals that stop the supervisor; blocked until its handler is installed
STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}
if __name__ == "__main__":  # first of all, before the slow imports below
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)

import argparse  # noqa: E402
import faulthandler  # noqa: E402
import logging  # noqa: E402
import os  # noqa: E402
import socket  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from multiprocessing.process import BaseProcess  # noqa: E402

from jobs.log_config import configure as configure_logging  # noqa: E402
from jobs.redis_server import public_url  # noqa: E402
from worker.settings import WorkerSettings  # noqa: E402

THREAD_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMBA_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)

log = logging.getLogger("worker.supervisor")


def threads_per_worker(n_workers: int, override: int | None = None) -> int:
    if override:
        return override
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, (cores or 1) // max(1, n_workers))


def set_thread_env(n_threads: int) -> None:
    """Set the thread counts of every numerical runtime, unless the user set them."""
    for var in THREAD_VARS:
        os.environ.setdefault(var, str(n_threads))


def run_worker(settings: WorkerSettings, name: str, burst: bool) -> None:
    """Body of one worker process."""
    # forked from the supervisor with the stop signals blocked: drop its handlers
    # (until RQ installs its own), then let a stop that came meanwhile end us
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    # `kill -USR1 <pid>` prints every thread's stack: how to see where a worker hangs
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    from redis import Redis

    from jobs import keys
    from jobs.retention import Policies
    from jobs.store import DirectoryStore

    from .hooks import AnalysisWorker, abandoned_job_handler
    from .tasks import TaskContext, check_task_path, install_context

    check_task_path()  # the path the service enqueues (jobs.artifacts) names our task
    redis = Redis.from_url(settings.require_redis_url())
    store = DirectoryStore(settings.DATA_DIR)
    policies = Policies.from_settings(settings)
    install_context(
        TaskContext(
            store=store,
            store_eigenvectors=settings.STORE_EIGENVECTORS,
            memory_limit_mb=settings.WORKER_MEMORY_LIMIT_MB or None,
            policies=policies,
        )
    )
    w = AnalysisWorker(
        [keys.QUEUE],
        connection=redis,
        name=name,
        maintenance_interval=settings.WORKER_MAINTENANCE_S,
        # an idle worker blocks on the queue for worker_ttl - 15 s and runs
        # maintenance (which finds abandoned jobs) only between blocks: make the
        # block as long as the maintenance interval, not RQ's default 405 s
        worker_ttl=settings.WORKER_MAINTENANCE_S + 15,
        job_monitoring_interval=settings.WORKER_MONITOR_S,
        exception_handlers=[abandoned_job_handler],
    )
    w.heartbeat_slack_s = settings.WORKER_HEARTBEAT_SLACK_S
    w.store, w.policies = store, policies
    w.sweep_grace_s = settings.SWEEP_GRACE_S
    # registering the worker writes to Redis: a full one would make it exit and be
    # restarted in a loop, so wait here instead
    pause = 1.0
    while w._redis_full_now():
        log.warning("redis is full: worker %s waits to start", name)
        time.sleep(pause)
        pause = min(pause * 2, 10.0)
    w.work(burst=burst, logging_level="INFO", with_scheduler=False)


class Supervisor:
    def __init__(self, settings: WorkerSettings, n: int, *, burst: bool, grace_s: float) -> None:
        import multiprocessing as mp

        self.settings = settings
        self.n = n
        self.burst = burst
        self.grace_s = grace_s
        self.ctx = mp.get_context("fork")
        self.children: dict[int, BaseProcess] = {}
        self.stopping_since: float | None = None
        self.cold_sent = False
        # per slot: when its worker started, its restart delay, when it restarts
        self.started_at: dict[int, float] = {}
        self.backoff: dict[int, float] = {}
        self.restart_at: dict[int, float] = {}

    def _spawn(self, slot: int) -> None:
        name = f"{socket.gethostname()}.{os.getpid()}.{slot}.{int(time.time())}"
        p = self.ctx.Process(
            target=run_worker,
            args=(self.settings, name, self.burst),
            name=f"worker-{slot}",
            daemon=False,
        )
        # the child must not run our handler for a stop meant for it (see the module doc)
        held = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            p.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, held)
        self.children[slot] = p
        self.started_at[slot] = time.monotonic()
        log.info("worker %d started: pid %s, name %s", slot, p.pid, name)

    def _signal_all(self, sig: int) -> None:
        for p in self.children.values():
            if p.is_alive() and p.pid:
                os.kill(p.pid, sig)

    def _on_stop(self, signum: int, frame: object) -> None:
        if self.stopping_since is None:
            log.info(
                "got %s: warm shutdown of %d worker(s) (grace %.0fs)",
                signal.Signals(signum).name,
                len(self.children),
                self.grace_s,
            )
            self.stopping_since = time.monotonic()
            self._signal_all(signal.SIGTERM)

    def run(self) -> int:
        signal.signal(signal.SIGINT, self._on_stop)
        signal.signal(signal.SIGTERM, self._on_stop)
        # a stop held since start-up is delivered here, and then no worker starts
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
        for slot in range(self.n):
            if self.stopping_since is None:
                self._spawn(slot)
        while self.children or (self.restart_at and self.stopping_since is None):
            time.sleep(0.2)
            now = time.monotonic()
            for slot, p in list(self.children.items()):
                if p.is_alive():
                    continue
                code = p.exitcode
                del self.children[slot]
                if self.stopping_since is not None or (self.burst and code == 0):
                    log.info("worker %d exited (%s)", slot, code)
                    continue
                # a worker process should never die on its own; keep the pool full.
                # The delay grows only while a slot keeps exiting young by itself (a
                # crash loop; killed by a signal, by the OOM killer or a person, is
                # not one), and one slot's delay never holds up the others (it used to
                # sleep here, and never reset: killed workers then cost the pool 30 s)
                if (code is not None and code < 0) or now - self.started_at.get(slot, now) > 10.0:
                    self.backoff[slot] = 1.0
                delay = self.backoff.get(slot, 1.0)
                self.backoff[slot] = min(delay * 2, 30.0)
                self.restart_at[slot] = now + delay
                log.error("worker %d died (exit %s): restarting in %.0fs", slot, code, delay)
            for slot, at in list(self.restart_at.items()):
                if self.stopping_since is not None:
                    self.restart_at.clear()
                elif now >= at:
                    del self.restart_at[slot]
                    self._spawn(slot)
            if (
                self.stopping_since is not None
                and not self.cold_sent
                and time.monotonic() - self.stopping_since > self.grace_s
            ):
                log.warning("grace period over: cold shutdown (running jobs will be retried)")
                self.cold_sent = True
                self._signal_all(signal.SIGTERM)
        log.info("all workers stopped")
        return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m worker.main", description=__doc__.split("\n")[0])
    ap.add_argument("--workers", type=int, default=None, help="worker processes (env WORKERS)")
    ap.add_argument("--burst", action="store_true", help="exit once the queue is empty")
    ap.add_argument(
        "--grace",
        type=float,
        default=30.0,
        help="seconds a running job may finish after a stop signal",
    )
    args = ap.parse_args(argv)
    settings = WorkerSettings()
    n = args.workers or settings.WORKERS
    threads = threads_per_worker(n, settings.WORKER_THREADS)
    set_thread_env(threads)
    # text, or JSON lines with LOG_FORMAT=json; job and cloud ids on a job's records
    configure_logging("worker", level="INFO")
    # the numerical stack, loaded once here and inherited by every fork (see above)
    import worker.tasks  # noqa: F401

    log.info(
        "redis %s, data %s, %d worker(s) x %d thread(s)",
        public_url(settings.REDIS_URL or ""),  # never the password
        settings.DATA_DIR.resolve(),
        n,
        threads,
    )
    return Supervisor(settings, n, burst=args.burst, grace_s=args.grace).run()


if __name__ == "__main__":
    sys.exit(main())
