"""Real scans through the real app: fragments, tables and flying pixels get a signature.

The two single-view scans in tests/data/ failed the whole job in the features
stage before (issue 14): "eigenvalues must be finite and non-negative" and
"values contain NaN or Inf".  Their islands of 6-9 points made the reduced
eigenproblem singular (hks.fragments).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_testkit import Env, analyse, assert_problem, upload, wait_job

from synthetic import csg
from synthetic.scanner import add_islands, add_table, random_direction, single_view

DATA = Path(__file__).resolve().parents[1] / "data"
REPRO = ("single-view-housing.npy", "single-view-calibration-cube.npy")


def _every_result(client: TestClient, cloud_id: str) -> dict[str, Any]:
    """The summary, after checking that every per-cloud result answers 200."""
    for path in (
        f"/v1/clouds/{cloud_id}/maxima?kind=persistent",
        f"/v1/clouds/{cloud_id}/maxima",
        f"/v1/clouds/{cloud_id}/segments",
        f"/v1/clouds/{cloud_id}/signature?scales=0",
        f"/v1/clouds/{cloud_id}/similar?mode=partial",
        f"/v1/clouds/{cloud_id}/similar",
    ):
        r = client.get(path)
        assert r.status_code == 200, (path, r.text)
    r = client.get(f"/v1/clouds/{cloud_id}")
    assert r.status_code == 200, r.text
    summary: dict[str, Any] = r.json()
    return summary


@pytest.mark.slow
@pytest.mark.parametrize("name", REPRO)
def test_single_view_repro_scans_succeed_with_every_result(
    client: TestClient, env: Env, name: str
) -> None:
    data = (DATA / name).read_bytes()
    r = upload(client, data, filename=name, params={})  # the defaults, as the user had
    assert r.status_code == 202, r.text
    job, _ = wait_job(client, r.json()["job_id"], timeout=300, env=env)
    assert job["status"] == "succeeded", f"{job}\n{env.worker_log()}"
    summary = _every_result(client, r.json()["cloud_id"])
    analysis = summary["extra"]["analysis"]
    assert analysis["unavailable"] == {}, analysis
    assert analysis["has_descriptor"] and analysis["n_features"] > 0
    frag = summary["diagnostics"]["fragments"]
    assert frag["n_dropped"] >= 1 and frag["n_components"] == frag["n_dropped"] + 1, frag
    assert any("small connected component" in w for w in summary["diagnostics"]["warnings"])
    ev = np.asarray(summary["eigenvalues"])
    assert np.all(np.isfinite(ev)) and ev.min() >= 0.0


@pytest.mark.slow
def test_scan_with_50_islands_a_table_and_flying_pixels_succeeds(
    client: TestClient, env: Env
) -> None:
    rng = np.random.default_rng(14)
    surface = csg.sample_part(csg.part("l_bracket", 0), 20000, seed=3, pose=False)
    up = np.array([0.0, 0.0, 1.0])
    view = single_view(surface, up + 0.4 * random_direction(rng), rng)
    scan = add_islands(add_table(view, up, rng), rng, n_islands=50, n_flying=60)
    f = analyse(
        client,
        scan,
        env=env,
        params={"n_eigenpairs": 40, "n_scales": 24, "remove_support_plane": True},
    )
    assert f.job["status"] == "succeeded", f"{f.job}\n{env.worker_log()}"
    summary = _every_result(client, f.cloud_id)
    diag = summary["diagnostics"]
    frag = diag["fragments"]
    # the documented rule: components below max(50 points, 1 %) go, the others stay
    kept = [size for size in frag["sizes"] if size >= frag["threshold"]]
    assert frag["n_components"] - frag["n_dropped"] == len(kept), frag
    assert frag["n_dropped"] >= 40, frag  # most islands have 15-60 points
    assert diag["preparation"]["support_plane"]["removed_points"] > 0, diag["preparation"]
    assert diag["preparation"]["isolated_points"] > 0
    # the part is what is left: about the view's size, not the table's
    assert 0.8 * view.shape[0] <= summary["n_points"] <= 1.05 * view.shape[0], summary["n_points"]
    # every uploaded row still has a representative
    r = client.get(f"/v1/clouds/{f.cloud_id}/signature", params={"scales": "0", "points": "input"})
    assert r.status_code == 200, r.text
    assert len(r.json()["values"]) == scan.shape[0]


def test_a_result_that_cannot_be_computed_is_409_with_the_reason(
    client: TestClient, env: Env
) -> None:
    # 20 eigenpairs: too few for the global descriptor (it needs 31); the job succeeds
    from synthetic import shapes

    f = analyse(client, shapes.cube(1500, seed=11), env=env, params={"n_eigenpairs": 20})
    assert f.job["status"] == "succeeded", f"{f.job}\n{env.worker_log()}"
    summary = client.get(f"/v1/clouds/{f.cloud_id}").json()
    reason = summary["extra"]["analysis"]["unavailable"]["descriptor"]
    assert "global descriptor could not be computed" in reason
    body = assert_problem(client.get(f"/v1/clouds/{f.cloud_id}/similar"), 409)
    assert body["type"].endswith("result-unavailable")
    assert "could not be computed" in body["detail"] and "eigen" in body["detail"], body


def test_partial_similar_gives_the_pose_of_the_scan_on_the_part(
    client: TestClient, env: Env
) -> None:
    from synthetic.scanner import apply, random_pose
    from synthetic.scans import plane_cut

    rng = np.random.default_rng(5)
    canon = csg.sample_part(csg.part("l_bracket", 0), 3000, seed=8, pose=False)
    diag = float(np.linalg.norm(np.ptp(canon, axis=0)))
    T_lib, T_scan = random_pose(rng, 3.0), random_pose(rng, 3.0)
    params = {"n_eigenpairs": 40, "n_scales": 24}
    lib = analyse(client, apply(T_lib, canon), env=env, params=params, name="bracket-model")
    scan_pts = csg.sample_part(csg.part("l_bracket", 0), 3000, seed=9, pose=False)
    scan = analyse(client, apply(T_scan, plane_cut(scan_pts, 0.3, seed=2)), env=env, params=params)
    assert lib.job["status"] == scan.job["status"] == "succeeded"
    r = client.get(f"/v1/clouds/{scan.cloud_id}/similar", params={"mode": "partial"})
    assert r.status_code == 200, r.text
    hit = next(h for h in r.json()["results"] if h["cloud_id"] == lib.cloud_id)
    # distance: the RMS over all of the scan's points, residual: over the best 80 %
    assert hit["pose"] is not None and 0 < hit["residual"] <= hit["distance"]
    assert 0.5 < hit["overlap"] <= 1.0
    T = np.asarray(hit["pose"])
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
    T_true = T_lib @ np.linalg.inv(T_scan)
    dR = T[:3, :3] @ T_true[:3, :3].T
    angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    assert angle < 2.0, angle
    centre = np.append(apply(T_scan, scan_pts).mean(axis=0), 1.0)
    assert np.linalg.norm((T @ centre - T_true @ centre)[:3]) < 0.01 * diag
