"""``python -m service.run`` (what ``make run`` calls): the whole system on one machine.

* no ``REDIS_URL``: starts a private redis-server with its data under
  ``DATA_DIR/redis`` (AOF, noeviction, 127.0.0.1 only, a generated password:
  see jobs/redis_server.py), and *supervises* it: if it dies it is started
  again on the same port and AOF after 1 s (doubling up to 30 s while it keeps
  dying young); meanwhile the API answers 503 with Retry-After and the workers
  wait and reconnect, so accepted jobs still end;
* ``WORKERS`` worker processes (``python -m worker.main``);
* uvicorn serving ``create_app(Settings())`` on ``HOST:PORT``.

Each child runs in its own session, so a Ctrl-C reaches only this process,
which then stops them in order: the HTTP server first (no new jobs), the
workers (running jobs get SHUTDOWN_GRACE_S to finish), Redis last (it writes
its AOF on the way out).  If the API or the worker supervisor dies, the rest
are stopped too and the exit status is non-zero.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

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


class PrivateRedis:
    """The private redis-server of ``make run``, restarted on its AOF when it dies."""

    def __init__(self, rdir: Path, port: int | None, maxmemory: str) -> None:
        self.rdir, self.maxmemory = rdir, maxmemory
        self.port = port or redis_server.free_port()  # kept across restarts
        self.password = redis_server.ensure_password(rdir)
        self.url = ""
        self.child: Child | None = None
        self.backoff = 1.0
        self.restart_at: float | None = None

    def start(self) -> Child:
        proc, self.url = redis_server.start(
            self.rdir, self.port, maxmemory=self.maxmemory, password=self.password
        )
        self.child = Child("redis", proc, 15)
        self.started = time.monotonic()
        log.info(
            "redis: %s, pid %d, data and log in %s (password in %s)",
            redis_server.public_url(self.url),
            proc.pid,
            self.rdir,
            self.rdir / redis_server.PASSWORD_FILE,
        )
        return self.child

    def watch(self) -> Child | None:
        """Restart a dead redis when its delay is over; the new child when it did."""
        assert self.child is not None
        now = time.monotonic()
        if self.restart_at is None:
            if self.child.proc.poll() is None:
                return None
            if now - self.started > 30.0:
                self.backoff = 1.0  # it ran a while: not a crash loop
            log.error(
                "redis exited with %s: restarting it on its AOF in %.0fs "
                "(the API answers 503 meanwhile)",
                self.child.proc.returncode,
                self.backoff,
            )
            self.restart_at = now + self.backoff
            self.backoff = min(self.backoff * 2, 30.0)
            return None
        if now < self.restart_at:
            return None
        self.restart_at = None
        try:
            self.start()
        except Exception as e:  # e.g. the port is taken: try again later
            log.error("redis did not start again: %s", e)
            self.restart_at = time.monotonic() + self.backoff
            self.backoff = min(self.backoff * 2, 30.0)
            return None
        return self.child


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
    redis = None
    try:
        if settings.REDIS_URL:
            log.info("redis: %s (REDIS_URL)", redis_server.public_url(settings.REDIS_URL))
        else:
            redis = PrivateRedis(data_dir / "redis", settings.REDIS_PORT, settings.REDIS_MAXMEMORY)
            children.append(redis.start())
            env["REDIS_URL"] = redis.url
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
            if redis is not None and (restarted := redis.watch()) is not None:
                children[0] = restarted
            dead = [c for c in children if c.proc.poll() is not None and c.name != "redis"]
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
