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
from service_testkit import (
    Env,
    analyse,
    analyse_all,
    assert_problem,
    ply_bytes,
    upload,
    wait_job,
)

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


@pytest.fixture(scope="module")
def repro_uploads(client: TestClient) -> dict[str, dict[str, Any]]:
    """Both repro scans uploaded at once (their ``POST /v1/clouds`` answers, by file
    name): the two workers analyse them side by side, each test waits for its own."""
    started = {}
    for name in REPRO:
        data = (DATA / name).read_bytes()
        r = upload(client, data, filename=name, params={})  # the defaults, as the user had
        assert r.status_code == 202, r.text
        started[name] = r.json()
    return started


@pytest.mark.slow
@pytest.mark.parametrize("name", REPRO)
def test_single_view_repro_scans_succeed_with_every_result(
    client: TestClient, env: Env, repro_uploads: dict[str, dict[str, Any]], name: str
) -> None:
    body = repro_uploads[name]
    job, _ = wait_job(client, body["job_id"], timeout=300, env=env)
    assert job["status"] == "succeeded", f"{job}\n{env.worker_log()}"
    summary = _every_result(client, body["cloud_id"])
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
    scan_pts = csg.sample_part(csg.part("l_bracket", 0), 3000, seed=9, pose=False)
    lib, scan = analyse_all(
        client,
        [
            (apply(T_lib, canon), "bracket-model"),
            (apply(T_scan, plane_cut(scan_pts, 0.3, seed=2)), None),
        ],
        env=env,
        params=params,
    )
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


def _two_parts_scan() -> tuple[np.ndarray, int, int]:
    """An L-bracket and a hex nut side by side (apart by a third of the bracket), and
    an island of 60 points: one scan, two parts."""
    bracket = csg.sample_part(csg.part("l_bracket", 0), 3000, seed=21, pose=False)
    nut = csg.sample_part(csg.part("hex_nut", 0), 2000, seed=22, pose=False)
    nut = nut - nut.min(axis=0) + [bracket[:, 0].max() + 0.6, 0.0, bracket[:, 2].min()]
    island = np.random.default_rng(23).random((60, 3)) * [0.2, 0.2, 0.0] + [0.0, -3.0, 0.0]
    return np.vstack([bracket, nut, island]), bracket.shape[0], nut.shape[0]


SPLIT_PARAMS = {"n_eigenpairs": 40, "n_scales": 24}


@pytest.mark.slow
def test_a_scan_of_two_parts_is_split_into_two_clouds_each_like_its_part(
    client: TestClient, env: Env
) -> None:
    from jobs import ids
    from synthetic.scanner import apply, random_pose

    rng = np.random.default_rng(24)
    models = []
    for family, seed in (("l_bracket", 31), ("hex_nut", 32), ("flange", 33)):
        model = csg.sample_part(csg.part(family, 0), 3000, seed=seed, pose=False)
        models.append((apply(random_pose(rng), model), family))
    library = {}
    for f, (_, family) in zip(
        analyse_all(client, models, env=env, params=SPLIT_PARAMS), models, strict=True
    ):
        assert f.job["status"] == "succeeded", f"{f.job}\n{env.worker_log()}"
        library[f.cloud_id] = family
    scan, n_bracket, n_nut = _two_parts_scan()
    params = {**SPLIT_PARAMS, "keep_parts": "separate"}
    r = upload(client, ply_bytes(scan), params=params, name="two parts")
    assert r.status_code == 202, r.text
    scan_id = r.json()["cloud_id"]
    job, _ = wait_job(client, r.json()["job_id"], env=env, timeout=120)
    assert job["status"] == "succeeded", f"{job}\n{env.worker_log()}"
    meta = client.get(f"/v1/clouds/{scan_id}").json()
    parts = meta["parts"]
    # the larger part first; ids derived from the scan's: the same scan, the same ids
    assert [p["index"] for p in parts] == [0, 1]
    assert [p["n_points"] for p in parts] == [n_bracket, n_nut], parts
    assert [(p["cloud_id"], p["job_id"]) for p in parts] == [
        ids.part_ids(scan_id, i) for i in (0, 1)
    ]
    assert meta["diagnostics"]["parts"]["n_dropped"] == 1  # the island made no part
    assert meta["part_of"] is None and meta["eigenvalues"] is None
    # the scan itself has no analysis: its results are its parts'
    body = assert_problem(client.get(f"/v1/clouds/{scan_id}/similar"), 409)
    assert body["type"].endswith("result-unavailable") and parts[0]["cloud_id"] in body["detail"]
    for part, family in zip(parts, ("l_bracket", "hex_nut"), strict=True):
        pj, _ = wait_job(client, part["job_id"], env=env, timeout=120)
        assert pj["status"] == "succeeded", f"{pj}\n{env.worker_log()}"
        pm = client.get(f"/v1/clouds/{part['cloud_id']}").json()
        assert pm["part_of"] == {"cloud_id": scan_id, "index": part["index"]}
        assert pm["name"] == f"two parts part {part['index'] + 1}"
        assert pm["params"]["keep_parts"] == "all" and pm["n_points"] == part["n_points"]
        r = client.get(f"/v1/clouds/{part['cloud_id']}/similar", params={"limit": 1000})
        assert r.status_code == 200, r.text
        nearest = [h["cloud_id"] for h in r.json()["results"] if h["cloud_id"] in library]
        assert library[nearest[0]] == family, (family, r.json()["results"][:5])
    # deleting the scan leaves its parts: each is a cloud of its own
    assert client.delete(f"/v1/clouds/{scan_id}").status_code == 204
    for part in parts:
        assert client.get(f"/v1/clouds/{part['cloud_id']}").status_code == 200


@pytest.mark.slow
def test_keep_parts_largest_analyses_one_part_of_the_scan(client: TestClient, env: Env) -> None:
    scan, n_bracket, _ = _two_parts_scan()
    f = analyse(client, scan, env=env, params={**SPLIT_PARAMS, "keep_parts": "largest"})
    assert f.job["status"] == "succeeded", f"{f.job}\n{env.worker_log()}"
    meta = client.get(f"/v1/clouds/{f.cloud_id}").json()
    assert meta["parts"] is None and meta["n_points"] == n_bracket
    assert meta["diagnostics"]["fragments"]["n_components"] == 3


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ({"keep_parts": "separate", "min_part_points": 10}, "min_part_points"),
        ({"keep_parts": "separate", "min_part_fraction": 1.5}, "min_part_fraction"),
        ({"keep_parts": "separate", "min_part_points": 80, "n_eigenpairs": 100}, "n_eigenpairs"),
        ({"keep_parts": "each"}, "keep_parts"),
    ],
)
def test_a_bad_part_size_is_422(client: TestClient, params: dict[str, Any], message: str) -> None:
    scan, _, _ = _two_parts_scan()
    body = assert_problem(upload(client, ply_bytes(scan), params=params), 422)
    assert message in body["detail"], body
