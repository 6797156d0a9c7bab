"""``python -m service.run`` (what ``make run`` calls): the whole system on one machine.

* no ``REDIS_URL``: starts a private redis-server with its data under
  ``DATA_DIR/redis`` (AOF, noeviction: see jobs/redis_server.py);
* ``WORKERS`` worker processes (``python -m worker.main``);
* uvicorn serving ``create_app(Settings())`` on ``HOST:PORT``.

Each child runs in its own session, so a Ctrl-C reaches only this process,
which then stops them in order: the HTTP server first (no new jobs), the
workers (running jobs get SHUTDOWN_GRACE_S to finish), Redis last (it writes
its AOF on the way out).  If any child dies, the rest are stopped too and the
exit status is non-zero.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time

from jobs import redis_server
from jobs.log_config import configure as configure_logging

from .settings import Settings

log = logging.getLogger("service.run")


class Child:
    def __init__(self, name: str, proc: subprocess.Popen[bytes], stop_timeout: float) -> None:
        self.name, self.proc, self.stop_timeout = name, proc, stop_timeout

    def stop(self) -> None:
        if self.proc.poll() is not None:
            return
        log.info("stopping %s (pid %d)", self.name, self.proc.pid)
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(self.stop_timeout)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop in %.0fs: killing it", self.name, self.stop_timeout)
            self.proc.kill()
            self.proc.wait()


def api_command(host: str, port: int, log_level: str = "warning") -> list[str]:
    """The command line of one API process (uvicorn over ``app_from_env``, with the
    bounded HTTP protocol of ``service.serve``).

    ``make run``, the benches and the restart tests all start the API this way."""
    return [
        sys.executable,
        "-m",
        "service.serve",
        "--factory",
        "service.app:app_from_env",
        "--host",
        host,
        "--port",
        str(port),
        "--log-level",
        log_level,
    ]


def main() -> int:
    settings = Settings()
    configure_logging("run", level="INFO")  # LOG_FORMAT=json: one JSON object a line
    data_dir = settings.DATA_DIR.resolve()
    data_dir.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "DATA_DIR": str(data_dir)}
    children: list[Child] = []  # in start order; stopped in reverse
    stop = {"signal": None}

    def on_signal(signum: int, frame: object) -> None:
        stop["signal"] = signum  # type: ignore[assignment]

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    code = 0
    try:
        if settings.REDIS_URL:
            log.info("redis: %s (REDIS_URL)", settings.REDIS_URL)
        else:
            rdir = data_dir / "redis"
            proc, url = redis_server.start(
                rdir, settings.REDIS_PORT, maxmemory=settings.REDIS_MAXMEMORY
            )
            children.append(Child("redis", proc, 15))
            env["REDIS_URL"] = url
            log.info("redis: %s, pid %d, data and log in %s", url, proc.pid, rdir)
        if settings.WORKERS > 0:
            proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "worker.main",
                    "--workers",
                    str(settings.WORKERS),
                    "--grace",
                    str(settings.SHUTDOWN_GRACE_S),
                ],
                env=env,
                start_new_session=True,
            )
            children.append(Child("workers", proc, settings.SHUTDOWN_GRACE_S + 15))
            log.info(
                "workers: %d, supervisor pid %d, data in %s", settings.WORKERS, proc.pid, data_dir
            )
        else:
            log.warning("WORKERS=0: jobs will queue until a worker runs elsewhere")
        proc = subprocess.Popen(
            api_command(settings.HOST, settings.PORT, settings.LOG_LEVEL),
            env=env,
            start_new_session=True,
        )
        children.append(Child("http", proc, 15))
        log.info(
            "http: http://%s:%d (docs at /docs), pid %d", settings.HOST, settings.PORT, proc.pid
        )
        if not (settings.API_KEYS or settings.API_KEYS_FILE):
            log.warning("no API keys configured: the API is OPEN (local use; see API_KEYS)")
        log.info("Ctrl-C stops everything")
        while stop["signal"] is None:
            dead = [c for c in children if c.proc.poll() is not None]
            if dead:
                for c in dead:
                    log.error("%s exited with %s: stopping the rest", c.name, c.proc.returncode)
                code = 1
                break
            time.sleep(0.3)
        if stop["signal"] is not None:
            log.info("got %s: shutting down", signal.Signals(stop["signal"]).name)
    except Exception as e:
        log.error("could not start: %s", e)
        code = 1
    finally:
        for c in reversed(children):
            c.stop()
    log.info("stopped")
    return code


if __name__ == "__main__":
    sys.exit(main())
