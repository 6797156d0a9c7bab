"""Helpers of the reliability tests: processes we start and kill, and result checks."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

from service.run import api_command

REPO = Path(__file__).resolve().parents[2]


def start_api(port: int, env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    """uvicorn serving ``service.app:app_from_env`` on 127.0.0.1:port, once it is ready."""
    out = open(log, "ab")  # noqa: SIM115 (the child holds it)
    proc = subprocess.Popen(
        api_command("127.0.0.1", port),
        cwd=REPO,
        env={**env, "PYTHONUNBUFFERED": "1"},
        stdout=out,
        stderr=subprocess.STDOUT,
    )
    out.close()
    deadline = time.monotonic() + 60
    while True:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"the API did not start:\n{log.read_text(errors='replace')}")
        time.sleep(0.1)


def start_workers(n: int, env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    out = open(log, "ab")  # noqa: SIM115
    proc = subprocess.Popen(
        [sys.executable, "-m", "worker.main", "--workers", str(n), "--grace", "2"],
        cwd=REPO,
        env={**env, "PYTHONUNBUFFERED": "1"},
        stdout=out,
        stderr=subprocess.STDOUT,
    )
    out.close()
    return proc


def stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM, timeout: float = 30) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def results_complete(data_dir: Path, cloud_id: str) -> str | None:
    """None if the stored results of a succeeded cloud are whole; else what is wrong."""
    d = data_dir / "clouds" / cloud_id
    res = d / "results"
    if not res.is_dir():
        return "no results directory"
    if list(d.glob(".results-*")):
        return "a staging directory was left behind"
    try:
        pts = np.load(res / "points.npy", mmap_mode="r")
        sig = np.load(res / "signature.npy", mmap_mode="r")
        times = np.load(res / "times.npy", mmap_mode="r")
        evals = np.load(res / "eigenvalues.npy", mmap_mode="r")
        idx = np.load(res / "input_index.npy", mmap_mode="r")
    except Exception as e:  # a half-written file does not load
        return f"unreadable array: {e}"
    n = pts.shape[0]
    if sig.shape != (n, times.shape[0]) or idx.shape != (n,) or evals.ndim != 1:
        return f"inconsistent shapes {pts.shape} {sig.shape} {times.shape} {idx.shape}"
    if not np.isfinite(np.asarray(sig[:, 0])).all():
        return "non-finite signature"
    return None


def kill_pid(pid: int) -> bool:
    try:
        os.kill(pid, signal.SIGKILL)
        return True
    except ProcessLookupError:
        return False
