"""Workers under stress: sharing jobs, killed work-horses, dead workers, cancellation.

A job whose process dies is retried (JOB_RETRIES=1 here) or failed with a
reason; never lost, never left running; and the worker pool survives it all.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from rq import Worker
from service_testkit import Env, ply_bytes, upload, wait_job, worker_env

from jobs import keys
from synthetic import shapes

pytestmark = pytest.mark.slow

# big enough that the eigensolve lasts a couple of seconds on one thread
BIG = 40_000


def _running_pid(client, env: Env, job_id: str, attempt: int) -> int:
    """Wait for ``attempt`` to reach the eigensolve; the pid of its work-horse."""
    job, _ = wait_job(
        client,
        job_id,
        env=env,
        timeout=120,
        poll=0.005,
        until=lambda j: (
            j["status"] in ("succeeded", "failed", "canceled")
            or (j["attempts"] == attempt and j["stage"] == "eigensolve")
        ),
    )
    assert job["status"] == "running", f"job ended before it could be killed: {job}"
    return int(env.redis.hget(keys.job(job_id), "pid") or 0)


def _parent(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[1])


def _gone(pid: int, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                    return True
        except FileNotFoundError:
            return True
        time.sleep(0.05)
    return False


def _wait_workers(env: Env, n: int = 2, timeout: float = 30.0) -> None:
    """``n`` registered workers (a dead one stays registered until its key expires,
    so this checks the pool is not short, not that each is alive)."""
    deadline = time.monotonic() + timeout
    while Worker.count(connection=env.redis) < n:
        assert time.monotonic() < deadline, f"worker pool did not recover\n{env.worker_log()}"
        time.sleep(0.1)


def _submit_big(client, seed: int) -> str:
    r = upload(client, ply_bytes(shapes.sphere(BIG, seed=seed)))
    assert r.status_code == 202, r.text
    return r.json()["job_id"]


def test_two_workers_share_the_jobs(client, env: Env) -> None:
    job_ids = [
        upload(client, ply_bytes(shapes.sphere(8000, seed=s))).json()["job_id"] for s in range(4)
    ]
    jobs = [wait_job(client, j, env=env)[0] for j in job_ids]
    assert all(j["status"] == "succeeded" for j in jobs), jobs
    assert len({j["worker"] for j in jobs}) == 2, [j["worker"] for j in jobs]


def test_killed_work_horse_is_retried_and_succeeds(client, env: Env) -> None:
    job_id = _submit_big(client, 1)
    pid = _running_pid(client, env, job_id, attempt=1)
    os.kill(pid, signal.SIGKILL)
    job, seen = wait_job(client, job_id, env=env, timeout=120)
    assert job["status"] == "succeeded", f"{job}\n{env.worker_log()}"
    assert job["attempts"] == 2
    retry = [j for j in seen if j["status"] == "queued" and j["attempts"] == 1]
    if retry:  # caught between the attempts: the reason of the first one is shown
        assert retry[0]["error"]["code"] == "worker_crashed"
    _wait_workers(env)


def test_work_horse_killed_on_every_attempt_fails_with_a_reason(client, env: Env) -> None:
    job_id = _submit_big(client, 2)
    for attempt in (1, 2):
        os.kill(_running_pid(client, env, job_id, attempt), signal.SIGKILL)
    job, _ = wait_job(client, job_id, env=env, timeout=60)
    assert job["status"] == "failed", job
    assert job["attempts"] == 2
    assert job["error"]["code"] == "worker_crashed"
    assert "signal 9" in job["error"]["detail"] and "2 attempt" in job["error"]["detail"]
    assert job["finished_at"] is not None
    _wait_workers(env)


def test_job_of_a_dead_worker_is_found_abandoned_and_retried(client, env: Env) -> None:
    """The whole worker dies (its work-horse with it): RQ's StartedJobRegistry
    cleanup in another worker raises AbandonedJobError once the job's heartbeat
    expires, and the job is retried."""
    job_id = _submit_big(client, 3)
    horse = _running_pid(client, env, job_id, attempt=1)
    worker = _parent(horse)
    os.kill(worker, signal.SIGKILL)  # first: else it would see its horse die (case 2)
    os.kill(horse, signal.SIGKILL)
    # found abandoned within the heartbeat slack and a maintenance pass or two (5 + 2 s
    # here); then the retry analyses BIG again, given the time the other BIG retries get
    retried, _ = wait_job(
        client,
        job_id,
        env=env,
        timeout=60,
        until=lambda j: j["attempts"] >= 2 or j["status"] in ("succeeded", "failed", "canceled"),
    )
    assert retried["attempts"] == 2, f"{retried}\n{env.worker_log()}"
    job, _ = wait_job(client, job_id, env=env, timeout=120)
    assert job["status"] == "succeeded", f"{job}\n{env.worker_log()}"
    assert job["attempts"] == 2
    log = env.log_path.read_text(errors="replace")
    assert "AbandonedJobError" in log or "stopped responding" in log, env.worker_log()
    _wait_workers(env)  # the supervisor replaced the dead worker


def test_cancel_a_running_job(client, env: Env) -> None:
    job_id = _submit_big(client, 4)
    pid = _running_pid(client, env, job_id, attempt=1)
    r = client.delete(f"/v1/jobs/{job_id}")
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "canceled" and r.json()["finished_at"]
    assert _gone(pid), "the work-horse of a canceled job kept running"
    time.sleep(1.0)
    job = client.get(f"/v1/jobs/{job_id}").json()
    assert job["status"] == "canceled" and job["attempts"] == 1
    cloud_id = job["cloud_id"]
    assert not (env.data_dir / "clouds" / cloud_id / "results").exists()
    _wait_workers(env)


def test_pool_still_serves_after_all_that(client, env: Env) -> None:
    r = upload(client, ply_bytes(shapes.cube(2000, seed=9)))
    job, _ = wait_job(client, r.json()["job_id"], env=env)
    assert job["status"] == "succeeded" and job["attempts"] == 1
    assert env.extra["workers"].poll() is None, "the worker supervisor exited"
    live = [w for w in Worker.all(connection=env.redis) if w.state in ("idle", "busy")]
    assert len(live) >= 2


def _supervisor(env: Env) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "worker.main", "--workers", "2", "--grace", "60"],
        env=worker_env(env),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.STDOUT,
    )


def _idle_workers_of(env: Env, supervisor_pid: int) -> int:
    """Workers of this supervisor (their names hold its pid) listening on the queue."""
    tag = f".{supervisor_pid}."
    return sum(1 for w in Worker.all(connection=env.redis) if tag in w.name and w.state == "idle")


def _stop_signals_blocked(pid: int) -> bool:
    """Whether ``pid`` holds SIGTERM blocked (its start-up, before the handler)."""
    with open(f"/proc/{pid}/status") as f:
        mask = next(line for line in f if line.startswith("SigBlk:")).split()[1]
    return bool(int(mask, 16) & (1 << (signal.SIGTERM - 1)))


def _stopped(proc: subprocess.Popen[bytes], within: float) -> float:
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(within + 7)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    return time.monotonic() - t0


def test_idle_workers_stop_promptly_on_sigterm(env: Env) -> None:
    """A warm shutdown of idle workers must not wait for the grace period
    (it used to hang in RQ's pub/sub teardown, see AnalysisWorker.subscribe)."""
    for _ in range(2):
        proc = _supervisor(env)
        deadline = time.monotonic() + 120  # start-up imports the numerical stack
        while _idle_workers_of(env, proc.pid) < 2:  # both up, subscribed and listening
            assert proc.poll() is None, f"the supervisor exited: {proc.returncode}"
            assert time.monotonic() < deadline, "the workers did not start"
            time.sleep(0.1)
        took = _stopped(proc, 8)
        assert proc.returncode == 0 and took < 8, (proc.returncode, took)


def test_sigterm_during_start_up_stops_the_supervisor_cleanly(env: Env) -> None:
    """A stop that arrives while the supervisor still imports (seconds) is held, not
    fatal: it exits 0 without starting a worker (it used to die with -15)."""
    proc = _supervisor(env)
    deadline = time.monotonic() + 30
    while not _stop_signals_blocked(proc.pid):  # our first line has run
        assert proc.poll() is None and time.monotonic() < deadline, proc.returncode
        time.sleep(0.001)
    took = _stopped(proc, 60)
    assert proc.returncode == 0, proc.returncode
    assert _idle_workers_of(env, proc.pid) == 0 and took < 60


def test_delete_of_a_cloud_whose_job_is_running(client, env: Env) -> None:
    job_id = _submit_big(client, 5)
    pid = _running_pid(client, env, job_id, attempt=1)
    cloud_id = client.get(f"/v1/jobs/{job_id}").json()["cloud_id"]
    assert client.delete(f"/v1/clouds/{cloud_id}").status_code == 204
    assert _gone(pid), "the work-horse of a deleted cloud kept running"
    time.sleep(1.0)
    assert not (env.data_dir / "clouds" / cloud_id).exists()
    assert client.get(f"/v1/jobs/{job_id}").status_code == 404
    assert not env.redis.exists(keys.job(job_id), keys.cloud(cloud_id))
