"""The sharp-feature studies, reduced (``--quick``): they run, write their outputs,
and their key numbers are sane.  Each runs as its command line does."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

import hks
from hks.sampling_criterion import sampling_criterion
from synthetic import parts

ROOT = Path(__file__).resolve().parents[2]
MAX_PNG_BYTES = 300_000


STUDIES = ("figure1.py", "estimators.py")
TIMEOUT_S = 120  # each, from its start


@dataclass
class Started:
    """A study's process (started by :func:`studies`) and where it writes."""

    proc: subprocess.Popen[bytes]
    out: Path
    log: Path
    t0: float


@pytest.fixture(scope="module")
def studies(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Started]]:
    """Both studies started at once, as their command lines: each is one process, so
    they run side by side on two cores (one after the other, they cost the sum)."""
    logs = tmp_path_factory.mktemp("studies-logs")
    started = {}
    for script in STUDIES:
        out = tmp_path_factory.mktemp(script.removesuffix(".py"))
        log = logs / f"{script}.log"
        with open(log, "wb") as f:  # a file, not a pipe: no study waits for its reader
            proc = subprocess.Popen(
                [sys.executable, str(ROOT / "studies" / script), "--quick", "--out", str(out)],
                stdout=f,
                stderr=subprocess.STDOUT,
                cwd=ROOT,
            )
        started[script] = Started(proc, out, log, time.monotonic())
    try:
        yield started
    finally:
        for s in started.values():  # one a failed test did not wait for
            if s.proc.poll() is None:
                s.proc.kill()
                s.proc.wait()


def _result(s: Started, script: str) -> dict:
    try:
        s.proc.wait(max(0.0, s.t0 + TIMEOUT_S - time.monotonic()))
    except subprocess.TimeoutExpired:
        s.proc.kill()
        s.proc.wait()
        raise AssertionError(f"{script} ran over {TIMEOUT_S} s") from None
    assert s.proc.returncode == 0, s.log.read_text(errors="replace")[-3000:]
    return json.loads((s.out / script.replace(".py", ".json")).read_text())


@pytest.fixture(scope="module")
def figure1(studies: dict[str, Started]) -> tuple[Path, dict]:
    return studies["figure1.py"].out, _result(studies["figure1.py"], "figure1.py")


@pytest.fixture(scope="module")
def estimators(studies: dict[str, Started]) -> tuple[Path, dict]:
    return studies["estimators.py"].out, _result(studies["estimators.py"], "estimators.py")


def test_figure1_outputs(figure1: tuple[Path, dict]) -> None:
    out, _ = figure1
    for name in ("figure1.png", "figure1_where.png", "figure1.md"):
        assert (out / name).stat().st_size > 1000
    for png in out.glob("*.png"):
        assert png.stat().st_size < MAX_PNG_BYTES
    md = (out / "figure1.md").read_text()
    assert "sharp_count" in md and "filleted_count" in md


def test_figure1_numbers(figure1: tuple[Path, dict]) -> None:
    _, res = figure1
    models = {m["name"]: m for m in res["models"]}
    assert set(models) == {"sharp", "filleted"}
    # the PCL areas lose area along sharp edges, not along fillets
    sharp, fil = models["sharp"], models["filleted"]
    assert -0.12 < sharp["area_estimated"] / sharp["area_exact"] - 1 < -0.01
    assert abs(fil["area_estimated"] / fil["area_exact"] - 1) < 0.03
    assert sharp["criterion"]["verdict"] == "fails_at_sharp_features"
    rows = res["highlighted"]
    assert rows and all(0 <= r["sharp_pct"] <= 100 and 0 <= r["filleted_pct"] <= 100 for r in rows)
    assert all(0 <= r["sharp_exact_pct"] <= 100 for r in rows)
    # pooled quantile thresholds highlight about the right share of both models together
    q90 = [r for r in rows if r["threshold"] == "pooled q90"]
    assert all(abs(0.5 * (r["sharp_pct"] + r["filleted_pct"]) - 10) < 0.5 for r in q90)
    where = {w["model"]: w for w in res["where"]}
    assert "sharp exact (mesh)" in where
    for w in where.values():
        parts_sum = sum(
            w[k] for k in ("convex corner", "concave corner", "convex edge", "concave edge", "face")
        )
        assert parts_sum == pytest.approx(100.0, abs=1e-6)


def test_estimators_outputs_and_numbers(estimators: tuple[Path, dict]) -> None:
    out, res = estimators
    for name in ("estimators.md", "estimators_eigen.png", "estimators_hks.png"):
        assert (out / name).stat().st_size > 1000
    for png in out.glob("*.png"):
        assert png.stat().st_size < MAX_PNG_BYTES
    # the reference is the 2x2x2 box's cotangent spectrum: lambda_1 (triple) ~ 1.04
    lam = res["references"]["0.0"]["eigenvalues"]
    assert lam[0] == pytest.approx(0.0, abs=1e-8)
    assert lam[1] == pytest.approx(1.0415, rel=0.01)
    rows = {(r["method"], r["r"], r["n"]): r for r in res["rows"]}
    n = max(r["n"] for r in res["rows"])
    sharp, fillet = rows[("spcl", 0.0, n)], rows[("spcl", 0.25, n)]
    assert sharp["eig_error"] < 0.15 and fillet["eig_error"] < 0.05
    # sharp edges cost accuracy: the same density does better on the filleted box
    assert fillet["eig_error"] < sharp["eig_error"]
    # the stars within 2 eps of an edge were 14-18 % small (docs/sharp-features.md)
    # until hks.creases measured them over the fold: --quick (3k points) +3.0 % at
    # the edges and -0.7 % on the faces, against below -5 % at the edges before
    assert abs(sharp["area_bias_edges"]) < 0.05 and abs(sharp["area_bias_faces"]) < 0.05
    # the literal cross-diagonal average is not a Laplacian: negative eigenvalues
    assert rows[("spcl_average", 0.0, min(r["n"] for r in res["rows"]))]["n_negative"] > 0
    assert rows[("pcl", 0.0, min(r["n"] for r in res["rows"]))]["max_imag"] > 0
    verdicts = {(c["r"], c["n"]): c["verdict"] for c in res["criterion"]}
    assert verdicts[(0.0, n)] == "fails_at_sharp_features"
    assert verdicts[(0.25, n)] == "fails"


def test_sampler_areas_match_the_analytic_areas() -> None:
    # estimated from the cloud alone (the SPCL's local Delaunay areas): on parts
    # without sharp edges they recover the sampler's analytic area
    for sample in (
        parts.rounded_box(6000, fillet_radius=0.3, seed=2),
        parts.union_of_cubes(8000, fillet_radius=0.2, seed=2),
    ):
        op = hks.estimate_operator(sample.points)
        assert op.total_area == pytest.approx(sample.area, rel=0.02)


def test_criterion_verdict_differs_between_sharp_and_filleted_union() -> None:
    sharp = sampling_criterion(parts.union_of_cubes(20000, seed=3).points)
    fillet = sampling_criterion(parts.union_of_cubes(20000, fillet_radius=0.2, seed=3).points)
    assert sharp.verdict == "fails_at_sharp_features"
    assert fillet.verdict == "fails"  # resolved, but eps = 0.043 > 0.2 / 16
    assert fillet.rho_resolved_min == pytest.approx(0.2, rel=0.15)
    big = sampling_criterion(parts.rounded_box(12000, fillet_radius=0.8, seed=3).points)
    assert big.verdict == "holds"
