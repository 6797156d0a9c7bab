"""The chaos soak and the load run, reduced (the full runs are in docs/reliability.md)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow


def test_chaos_soak_reduced_loses_nothing(tmp_path: Path) -> None:
    out = tmp_path / "chaos.json"
    cmd = [sys.executable, "bench/chaos.py", "--jobs", "16", "--kill-every", "1.5"]
    cmd += ["--drain-timeout", "150", "--json", str(out)]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stdout + p.stderr
    fig = json.loads(out.read_text())
    assert fig["accepted"] == 16 and fig["lost"] == 0 and fig["incomplete_results"] == 0
    assert fig["succeeded"] + fig["failed"] == 16
    # failures only after the bounded retries were spent on kills
    assert set(fig["failed_reasons"]) <= {"worker_crashed", "worker_lost"}, fig


def test_load_reduced(tmp_path: Path) -> None:
    out = tmp_path / "load.json"
    cmd = [sys.executable, "bench/load.py", "--clients", "6", "--points", "2000"]
    cmd += ["--params", '{"n_eigenpairs": 12, "n_scales": 8}', "--timeout", "150"]
    cmd += ["--json", str(out)]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stdout + p.stderr
    fig = json.loads(out.read_text())
    assert fig["outcomes"] == {"succeeded": 6} and not fig["failures"]


def test_compose_requires_api_keys() -> None:
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    env = compose["services"]["service"]["environment"]
    assert str(env["REQUIRE_API_KEYS"]).lower() == "true"
    assert "API_KEYS" in env
