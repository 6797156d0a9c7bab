"""How we run a Redis of our own (``make run`` without REDIS_URL, and the tests).

The persistence policy lives here once (docker-compose.yml spells the same
flags for the redis container, and a test holds the two together):

* ``appendonly yes`` + ``appendfsync everysec``: job state survives a crash or
  restart, losing at most about one second of writes;
* ``maxmemory-policy noeviction``: Redis refuses writes when full rather than
  silently evicting job records or queue entries.

Access: it listens on 127.0.0.1 only and, as ``make run`` starts it, needs a
password (RQ unpickles job payloads: whoever can write to this Redis can run
code as the worker).  The password is generated once (``ensure_password``),
kept in ``DATA_DIR/redis/password`` (0600, the directory 0700) and handed to
redis-server in a 0600 config file, never on a command line that ``ps`` shows;
the API and the workers get it inside the ``REDIS_URL`` of their environment.
"""

from __future__ import annotations

import os
import secrets
import shutil
import socket
import subprocess
import time
from pathlib import Path
from urllib.parse import quote, urlsplit, urlunsplit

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


PASSWORD_FILE = "password"
CONFIG_FILE = "redis.conf"


def ensure_password(data_dir: Path) -> str:
    """The private Redis' password: read from ``data_dir/password``, made on first use."""
    data_dir.mkdir(parents=True, exist_ok=True)
    os.chmod(data_dir, 0o700)
    path = data_dir / PASSWORD_FILE
    try:
        pw = path.read_text().strip()
        if pw:
            os.chmod(path, 0o600)
            return pw
    except FileNotFoundError:
        pass
    pw = secrets.token_urlsafe(32)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(pw + "\n")
    return pw


def _write_config(data_dir: Path, password: str) -> Path:
    path = data_dir / CONFIG_FILE
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(f'requirepass "{password}"\n')
    os.chmod(path, 0o600)
    return path


def public_url(url: str) -> str:
    """``url`` without its credentials (for logs)."""
    parts = urlsplit(url)
    host = parts.hostname or ""
    netloc = host + (f":{parts.port}" if parts.port else "")
    return urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))


def command(
    port: int, data_dir: Path, *, maxmemory: str = "1gb", config: Path | None = None
) -> list[str]:
    return [
        redis_server_binary(),
        *([str(config)] if config is not None else []),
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
    data_dir: Path,
    port: int | None = None,
    *,
    maxmemory: str = "1gb",
    timeout_s: float = 15.0,
    password: str | None = None,
) -> tuple[subprocess.Popen[bytes], str]:
    """Start redis-server in ``data_dir``; returns the process and its URL once it
    answers (with ``password`` in it, when one is given)."""
    data_dir.mkdir(parents=True, exist_ok=True)
    port = port or free_port()
    config = _write_config(data_dir, password) if password else None
    # own session: a Ctrl-C in the terminal must not stop Redis before the
    # workers and the service that still write to it
    proc = subprocess.Popen(
        command(port, data_dir, maxmemory=maxmemory, config=config),
        stdout=subprocess.DEVNULL,
        start_new_session=True,
    )
    auth = f":{quote(password, safe='')}@" if password else ""
    url = f"redis://{auth}127.0.0.1:{port}/0"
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
