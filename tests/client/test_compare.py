"""``HKSClient.compare`` and ``hks compare`` against the real app (issue 14)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from service_testkit import ply_bytes

from api_schemas.jobs import JobStatus
from hks_client import HKSClient
from hks_client import errors as E
from hks_client.cli import cli
from service.render import decode_png
from synthetic import scans, shapes

PARAMS = {"n_eigenpairs": 40, "n_scales": 24}


@pytest.fixture(scope="module")
def hc(client) -> HKSClient:  # type: ignore[no-untyped-def]
    return HKSClient(http=client)


@pytest.fixture(scope="module")
def pair(hc: HKSClient) -> tuple[str, str]:
    """A torus and a resampled copy of it moved by a known pose."""
    ids = []
    R = scans.random_rotation(3)
    for pts in (shapes.torus(4000, seed=1), shapes.torus(3000, seed=2) @ R.T + [5.0, 1.0, 0.0]):
        created = hc.upload(ply_bytes(pts), filename="torus.ply", params=PARAMS)
        assert hc.wait(created.job_id, timeout=180).status == JobStatus.SUCCEEDED
        ids.append(created.cloud_id)
    return ids[0], ids[1]


def test_client_compare(hc: HKSClient, pair: tuple[str, str]) -> None:
    ref, scan = pair
    c = hc.compare(scan, ref, tolerance=0.01)
    assert c.reference == ref and c.tolerance == 0.01 and c.reference_kind.value == "points"
    # two samplings of one surface: the deviation is the fit's error only
    assert c.rms < 0.002 and c.within_tolerance > 0.99
    # from the pose found, frozen: the same deviations
    frozen = hc.compare(
        scan, ref, tolerance=0.01, pose=np.asarray(c.registration.pose), refine=False
    )
    assert frozen.registration.source.value == "given"
    assert frozen.rms == pytest.approx(c.rms, rel=1e-6)
    with pytest.raises(E.NotFound):
        hc.compare(scan, "cld_00000000000000000000000000")
    with pytest.raises(E.InvalidInput):
        hc.compare(scan, ref, pose=np.eye(3))


def test_cli_compare(live_url: str, pair: tuple[str, str], tmp_path: Path) -> None:
    ref, scan = pair
    png = tmp_path / "dev.png"
    r = CliRunner().invoke(
        cli,
        ["compare", scan, ref, "--server", live_url, "--tolerance", "0.01", "--picture", str(png)],
        catch_exceptions=False,
    )
    assert r.exit_code == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert lines[0].startswith("# points reference, pose by features")
    assert " rms " in lines[1] and "within" in lines[1]
    assert lines[2].split("\t")[:3] == ["x", "y", "z"]
    assert decode_png(png.read_bytes()).shape == (480, 640, 3)
    r = CliRunner().invoke(cli, ["compare", scan, ref, "--server", live_url, "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout)["scan"] == scan
    r = CliRunner().invoke(
        cli, ["compare", scan, "cld_00000000000000000000000000", "--server", live_url]
    )
    assert r.exit_code == E.EXIT_NOT_FOUND, r.stderr
