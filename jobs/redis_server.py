"""How we run a Redis of our own (``make run`` without REDIS_URL, and the tests).

The persistence policy lives here once (docker-compose.yml spells the same
flags for the redis container, and a test holds the two together):

* ``appendonly yes`` + ``appendfsync everysec``: job state survives a crash or
  restart, losing at most about one second of writes;
* ``maxmemory-policy noeviction``: Redis refuses writes when full rather than
  silently evicting job records or queue entries.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
from pathlib import Path

from redis import Redis

POLICY_ARGS = (
    "--appendonly",
    "yes",
    "--appendfsync",
    "everysec",
    "--maxmemory-policy",
    "noeviction",
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def redis_server_binary() -> str:
    path = shutil.which("redis-server")
    if path is None:
        raise FileNotFoundError(
            "redis-server is not installed: run `make setup` (it installs it) or set REDIS_URL"
        )
    return path


def command(port: int, data_dir: Path, *, maxmemory: str = "1gb") -> list[str]:
    return [
        redis_server_binary(),
        "--port",
        str(port),
        "--bind",
        "127.0.0.1",
        "--dir",
        str(data_dir),
        "--logfile",
        str(data_dir / "redis.log"),
        "--daemonize",
        "no",
        "--save",
        "",
        "--maxmemory",
        maxmemory,
        *POLICY_ARGS,
    ]


def start(
    data_dir: Path, port: int | None = None, *, maxmemory: str = "1gb", timeout_s: float = 15.0
) -> tuple[subprocess.Popen[bytes], str]:
    """Start redis-server in ``data_dir``; returns the process and its URL once it answers."""
    data_dir.mkdir(parents=True, exist_ok=True)
    port = port or free_port()
    # own session: a Ctrl-C in the terminal must not stop Redis before the
    # workers and the service that still write to it
    proc = subprocess.Popen(
        command(port, data_dir, maxmemory=maxmemory),
        stdout=subprocess.DEVNULL,
        start_new_session=True,
    )
    url = f"redis://127.0.0.1:{port}/0"
    deadline = time.monotonic() + timeout_s
    client = Redis.from_url(url, socket_connect_timeout=0.5)
    try:
        while True:
            if proc.poll() is not None:
                raise RuntimeError(
                    f"redis-server exited with {proc.returncode}; see {data_dir / 'redis.log'}"
                )
            try:
                if client.ping():
                    return proc, url
            except Exception:
                if time.monotonic() > deadline:
                    proc.kill()
                    raise TimeoutError(f"redis-server did not answer on {url}") from None
                time.sleep(0.05)
    finally:
        client.close()
