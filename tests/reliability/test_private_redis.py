"""The private Redis of ``python -m service.run`` (what ``make run`` runs), issue 13
items 16 and 17: it needs a generated password, and when it is killed with SIGKILL
while jobs are queued and running, ``run`` starts it again on its AOF instead of
stopping everything; the API answers 503 with Retry-After meanwhile, the workers
reconnect, and every job accepted more than a second before the crash (AOF
``appendfsync everysec``) still ends ``succeeded``.
"""

from __future__ import annotations

import json
import os
import re
import signal
import stat
import time
from pathlib import Path

import httpx
import pytest
from make_corpus import FAST
from redis import Redis
from redis.exceptions import AuthenticationError, ResponseError
from service_testkit import ply_bytes, start_service_run, wait_ready

from jobs.redis_server import free_port
from synthetic import shapes

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow


def test_private_redis_has_a_password_and_survives_kill_9(tmp_path: Path) -> None:
    port, redis_port = free_port(), free_port()
    data = tmp_path / "var"
    proc, log = start_service_run(
        tmp_path,
        port,
        redis_port,
        # a job whose worker died with the Redis connection is found abandoned in seconds
        WORKER_MAINTENANCE_S="2",
        WORKER_MONITOR_S="1",
        WORKER_HEARTBEAT_SLACK_S="5",
    )
    base = f"http://127.0.0.1:{port}"
    try:
        wait_ready(base, proc, log, 60)
        # -- item 16: a password, kept 0600 in a 0700 directory, not on the command line
        rdir = data / "redis"
        pw_file = rdir / "password"
        assert stat.S_IMODE(pw_file.stat().st_mode) == 0o600
        assert stat.S_IMODE(rdir.stat().st_mode) == 0o700
        password = pw_file.read_text().strip()
        assert len(password) >= 32
        anonymous = Redis(host="127.0.0.1", port=redis_port, socket_timeout=2)
        with pytest.raises((AuthenticationError, ResponseError)):
            anonymous.set("owned", "1")
        anonymous.close()
        pid = int(re.findall(r"redis: \S+, pid (\d+)", log.read_text())[-1])
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
        assert password not in cmdline and password not in log.read_text()
        assert "127.0.0.1" in cmdline
        authed = Redis(host="127.0.0.1", port=redis_port, password=password, socket_timeout=2)
        assert authed.ping() and not authed.exists("owned")
        authed.close()

        # -- item 17: six jobs accepted, Redis killed, all of them still succeed
        accepted = []
        for seed in range(6):
            r = httpx.post(
                base + "/v1/clouds",
                files={"file": ("s.ply", ply_bytes(shapes.sphere(1500, seed=900 + seed)))},
                data={"params": json.dumps(FAST)},
                timeout=10,
            )
            assert r.status_code == 202, r.text
            accepted.append(r.json())
        time.sleep(1.5)  # older than one AOF fsync
        os.kill(pid, signal.SIGKILL)
        saw_503 = False
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            r = httpx.get(base + f"/v1/jobs/{accepted[0]['job_id']}", timeout=15)
            if r.status_code == 503:
                assert r.headers.get("retry-after"), r.headers
                assert r.headers["content-type"].startswith("application/problem+json")
                saw_503 = True
            elif r.status_code == 200 and saw_503:
                break  # redis is back
            else:
                assert r.status_code in (200, 503), r.text
            time.sleep(0.05)
        assert saw_503, "the API never noticed the outage"
        deadline = time.monotonic() + 180
        for a in accepted:
            while True:
                assert proc.poll() is None, f"run exited:\n{log.read_text()}"
                try:
                    r = httpx.get(base + f"/v1/jobs/{a['job_id']}", timeout=10)
                except httpx.HTTPError:
                    r = None
                ended = ("succeeded", "failed", "canceled")
                if r is not None and r.status_code == 200 and r.json()["status"] in ended:
                    break
                assert time.monotonic() < deadline, f"{r and r.text}\n{log.read_text()[-4000:]}"
                time.sleep(0.3)
            assert r.json()["status"] == "succeeded", r.json()
        assert proc.poll() is None, "run stopped after the Redis crash"
        text = log.read_text()
        assert "restarting it on its AOF" in text, text[-3000:]
        new_pid = int(re.findall(r"redis: \S+, pid (\d+)", text)[-1])
        assert new_pid != pid
    finally:
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(90)
    assert code == 0, log.read_text()[-3000:]
