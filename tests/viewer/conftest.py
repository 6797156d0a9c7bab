"""Fixtures of the viewer tests: the live server of ``tests/fixtures/service_fixtures.py``
(real uvicorn, redis-server and workers) and a headless Chromium (Debian's ``chromium``,
installed by ``make setup``)."""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest
from headless_chromium import FLAGS
from service_fixtures import client, cube, env, live_url, settings, sphere, workers

# instances of this directory's own (one Redis, one set of workers, one server)
__all__ = ["client", "cube", "env", "live_url", "settings", "sphere", "workers"]

CHROMIUM_FLAGS = (*FLAGS, "--virtual-time-budget=15000")


class Browser:
    def __init__(self, exe: str) -> None:
        self.exe = exe

    def _run(self, url: str, *extra: str) -> subprocess.CompletedProcess[str]:
        # a headless Chromium that exits non-zero on a loaded machine is the
        # browser's flake, not the page's: one fresh profile and one more try
        for _attempt in range(2):
            with tempfile.TemporaryDirectory(prefix="hks-chromium-") as profile:
                r = subprocess.run(
                    [self.exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *extra, url],
                    capture_output=True,
                    text=True,
                    timeout=120,
                )
            if r.returncode == 0:
                return r
        raise AssertionError(f"chromium failed ({r.returncode}): {r.stderr[-2000:]}")

    def screenshot(self, url: str, path: Path, *, size: tuple[int, int] = (820, 620)) -> Path:
        self._run(url, f"--screenshot={path}", f"--window-size={size[0]},{size[1]}")
        assert path.exists() and path.stat().st_size > 0, f"no screenshot of {url}"
        return path

    def dom(self, url: str, *flags: str) -> str:
        return self._run(url, *flags, "--dump-dom").stdout


@pytest.fixture(scope="session")
def browser() -> Browser:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.fail(
            "chromium is not installed: the viewer test needs a real headless browser "
            "(`make setup` installs Debian's chromium; or apt-get install chromium)",
            pytrace=False,
        )
    return Browser(exe)
