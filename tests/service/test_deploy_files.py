"""Dockerfile and docker-compose.yml, read against what they name (no Docker engine here)."""

from __future__ import annotations

import importlib
import importlib.util
import re
from pathlib import Path
from typing import Any

import pytest
import yaml

from jobs.redis_server import POLICY_ARGS

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return yaml.safe_load((REPO / "docker-compose.yml").read_text())


def _check_command(cmd: list[str]) -> None:
    """Every ``-m module`` exists, and every ``--factory module:attr`` is callable."""
    assert cmd[0] in ("python", "redis-server"), cmd
    if "-m" in cmd:
        module = cmd[cmd.index("-m") + 1]
        assert importlib.util.find_spec(module) is not None, module
    if "--factory" in cmd:
        mod, attr = cmd[cmd.index("--factory") + 1].split(":")
        assert callable(getattr(importlib.import_module(mod), attr)), attr


def test_services_and_their_commands(compose) -> None:
    services = compose["services"]
    assert {"redis", "service", "worker"} <= services.keys()
    for name in ("service", "worker"):
        _check_command(services[name]["command"])
    assert services["worker"]["command"][:3] == ["python", "-m", "worker.main"]
    assert "service.app:app_from_env" in services["service"]["command"]


def test_redis_is_durable_and_never_evicts(compose) -> None:
    redis = compose["services"]["redis"]
    cmd = " ".join(redis["command"])
    pairs = [" ".join(POLICY_ARGS[i : i + 2]) for i in range(0, len(POLICY_ARGS), 2)]
    for pair in pairs:  # the same policy as the private Redis of make run
        assert pair in cmd, pair
    assert "redis-cli" in redis["healthcheck"]["test"]
    for name in ("service", "worker"):
        env = compose["services"][name]["environment"]
        assert env["REDIS_URL"].startswith("redis://redis:"), env
        assert compose["services"][name]["depends_on"]["redis"]["condition"] == "service_healthy"


def test_service_and_workers_share_the_artifact_volume(compose) -> None:
    mounts = {}
    for name in ("service", "worker"):
        svc = compose["services"][name]
        (vol,) = [v for v in svc["volumes"] if v.endswith(":" + svc["environment"]["DATA_DIR"])]
        mounts[name] = vol
    assert mounts["service"] == mounts["worker"]
    assert mounts["service"].split(":")[0] in compose["volumes"]


def test_worker_can_be_scaled(compose) -> None:
    worker = compose["services"]["worker"]
    # a fixed name or host port would make --scale worker=N fail
    assert "container_name" not in worker and "ports" not in worker
    assert worker["image"] == compose["services"]["service"]["image"]


def test_dockerfile() -> None:
    text = (REPO / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim-bookworm", text, re.M)
    for pkg in ("libusb-1.0-0", "libgl1", "libgomp1", "libsuitesparse-dev", "build-essential"):
        assert pkg in text, pkg
    users = re.findall(r"^USER (\S+)", text, re.M)
    assert users and users[-1] not in ("root", "0")
    for line in re.findall(r"^COPY (.+)$", text, re.M):
        for src in line.split()[:-1]:
            assert (REPO / src).exists(), src
    cmd = re.search(r"^CMD (\[.*\])", text, re.M)
    assert cmd is not None
    _check_command(yaml.safe_load(cmd.group(1)))


def test_make_run_starts_the_service_runner() -> None:
    make = (REPO / "Makefile").read_text()
    run = re.search(r"^run:.*\n((?:\t.*\n)+)", make, re.M)
    assert run is not None and "-m service.run" in run.group(1)
    assert importlib.util.find_spec("service.run") is not None
