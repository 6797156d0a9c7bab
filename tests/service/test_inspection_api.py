"""Inspection over the real app, a real Redis and real workers (issue 14):
``GET /v1/clouds/{scan}/compare/{reference}`` and ``render.png?compare=``.

References are dense noiseless samples uploaded as point clouds (the surface is
then the fitted local surface of their points), and a mesh reference: the
bracket uploaded as a binary STL, whose triangles the worker stores as
``Artifact.MESH_FACES``.  Scans are sparser,
noisy (0.2 % of the diagonal, as a scanner), in a random pose and far from the
origin.
"""

from __future__ import annotations

import io
import math
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from mesh_parts import binary_stl_bytes
from service_testkit import Env, assert_problem, ply_bytes, upload, wait_job

from jobs.artifacts import Artifact
from jobs.store import DirectoryStore
from service.render import decode_png
from synthetic import parts, scans, shapes
from synthetic.meshes import add_bump, bracket, sample_mesh

PARAMS = {"n_eigenpairs": 40, "n_scales": 24}
NOISE = 0.002  # of the diagonal
BUMP_CENTRE = np.array([1.75, 0.0, 0.25])  # on the bracket's y = 0 face


def _pose(seed: int) -> tuple[np.ndarray, np.ndarray]:
    return scans.random_rotation(seed), np.random.default_rng(seed).uniform(-300, 300, 3)


@pytest.fixture(scope="module")
def pair(client: TestClient, env: Env) -> dict[str, Any]:
    """Two references and three scans (analysed in parallel on the two workers)."""
    rng = np.random.default_rng(7)
    union = parts.union_of_cubes(7000, fillet_radius=0.15, seed=1).points
    union_diag = float(np.linalg.norm(np.ptp(union, axis=0)))
    scan_u = parts.union_of_cubes(4000, fillet_radius=0.15, seed=2).points
    scan_u = scan_u + rng.normal(0, NOISE * union_diag, scan_u.shape)
    V, F = bracket()
    diag = float(np.linalg.norm(np.ptp(V, axis=0)))
    ref_b, _ = sample_mesh(V, F, 7000, seed=1)
    pts, nrm = sample_mesh(V, F, 4000, seed=2)
    noisy = pts + rng.normal(0, NOISE * diag, pts.shape)
    bumped = add_bump(noisy, nrm, BUMP_CENTRE, 0.4, 0.01 * diag)
    R1, t1 = _pose(1)
    R2, t2 = _pose(2)
    R3, t3 = _pose(3)
    offset = np.array([1000.0, -250.0, 42.0])
    Vm, Fm = bracket(subdivide=8)  # ~5,000 vertices on the same surface
    clouds = {
        "bracket_mesh": Vm,
        "union": union + offset,
        "union_scan": scan_u @ R1.T + t1,
        "bracket": ref_b,
        "bracket_scan": noisy @ R2.T + t2,
        "bracket_bump": bumped @ R3.T + t3,
    }
    started = {}
    for name, p in clouds.items():
        if name == "bracket_mesh":  # the CAD model itself, as a mesh upload (STL)
            body, filename = binary_stl_bytes(p, Fm), "bracket.stl"
        else:
            body, filename = ply_bytes(p), "part.ply"
        r = upload(client, body, filename=filename, params=PARAMS, name=name)
        assert r.status_code == 202, r.text
        started[name] = r.json()
    ids = {}
    for name, body in started.items():
        job, _ = wait_job(client, body["job_id"], timeout=300, poll=0.2, env=env)
        assert job["status"] == "succeeded", f"{name}: {job}\n{env.worker_log()}"
        ids[name] = body["cloud_id"]
    # the worker stored the mesh's triangles (compare's exact reference surface)
    store = DirectoryStore(env.data_dir)
    faces = np.asarray(store.open_array(ids["bracket_mesh"], Artifact.MESH_FACES))
    assert faces.ndim == 2 and faces.shape[1] == 3 and faces.shape[0] >= Fm.shape[0]
    return {
        "ids": ids,
        "union_sigma": NOISE * union_diag,
        "union_offset": offset,
        "sigma": NOISE * diag,
        "diag": diag,
        "poses": {"union_scan": (R1, t1), "bracket_scan": (R2, t2), "bracket_bump": (R3, t3)},
    }


def _compare(client: TestClient, scan: str, ref: str, **params: Any) -> dict[str, Any]:
    r = client.get(f"/v1/clouds/{scan}/compare/{ref}", params=params)
    assert r.status_code == 200, r.text
    return r.json()  # type: ignore[no-any-return]


def test_scan_against_its_reference_has_the_noise_as_rms(
    client: TestClient, pair: dict[str, Any]
) -> None:
    ids = pair["ids"]
    # a point reference blurs sharp edges over ~2 of its spacings: the sharp bracket
    # (7,000 reference points) measures 1.12-1.13 sigma where its mesh gives 1.00-1.05
    # (tests/core/test_inspection.py); the filleted part meets the 10 % bound
    for scan, ref, sigma, bound in (
        ("union_scan", "union", pair["union_sigma"], 1.1),
        ("bracket_scan", "bracket", pair["sigma"], 1.2),
    ):
        c = _compare(client, ids[scan], ids[ref])
        assert c["reference_kind"] == "points" and c["registration"]["source"] == "features"
        assert c["rms"] < bound * sigma, (scan, c["rms"] / sigma)
        assert c["n_points"] > 3500 and 0.95 < c["within_tolerance"] <= 1.0
        assert c["p95"] <= c["max"] and c["rms"] <= c["max"]
        # default tolerance: 0.5 % of the reference's diagonal
        bbox = client.get(f"/v1/clouds/{ids[ref]}").json()["bbox"]
        ref_diag = math.dist(bbox["min"], bbox["max"])
        assert c["tolerance"] == pytest.approx(0.005 * ref_diag)


def test_scan_against_its_mesh(client: TestClient, pair: dict[str, Any]) -> None:
    """The issue's bound: against its own mesh, RMS below the noise plus 10 %; and
    the bump, at its place, the largest region out of tolerance."""
    ids, sigma, diag = pair["ids"], pair["sigma"], pair["diag"]
    c = _compare(client, ids["bracket_scan"], ids["bracket_mesh"])
    assert c["reference_kind"] == "mesh" and c["registration"]["source"] == "features"
    assert c["rms"] < 1.1 * sigma, c["rms"] / sigma
    b = _compare(client, ids["bracket_bump"], ids["bracket_mesh"])
    top = b["regions"][0]
    assert np.linalg.norm(np.asarray(top["centre"]) - BUMP_CENTRE) < 0.02 * diag, top
    assert top["max_deviation"] > 0.8 * 0.01 * diag


def test_the_pose_maps_the_scan_onto_the_reference(
    client: TestClient, pair: dict[str, Any]
) -> None:
    """The bracket has no symmetry: the pose is the inverse of the one applied."""
    ids = pair["ids"]
    c = _compare(client, ids["bracket_scan"], ids["bracket"])
    T = np.asarray(c["registration"]["pose"])
    R, t = pair["poses"]["bracket_scan"]
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
    angle = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3] @ R) - 1) / 2, -1, 1)))
    assert angle < 1.0
    assert np.linalg.norm(T[:3, :3] @ t + T[:3, 3]) < 0.01 * pair["diag"]
    # the pose given back as the initial one gives the same answer, without features
    pose = ",".join(repr(float(x)) for x in T.ravel())
    again = _compare(client, ids["bracket_scan"], ids["bracket"], pose=pose)
    assert again["registration"]["source"] == "given"
    assert again["rms"] == pytest.approx(c["rms"], rel=0.02)
    frozen = _compare(client, ids["bracket_scan"], ids["bracket"], pose=pose, refine="false")
    assert frozen["registration"]["refined"] is False
    assert np.allclose(frozen["registration"]["pose"], T)


def test_bump_is_the_largest_region_at_the_right_place(
    client: TestClient, pair: dict[str, Any]
) -> None:
    ids, diag = pair["ids"], pair["diag"]
    c = _compare(client, ids["bracket_bump"], ids["bracket"])
    assert c["regions"], c
    top = c["regions"][0]
    # the reference was uploaded in its own coordinates: the bump's centre is known there
    assert np.linalg.norm(np.asarray(top["centre"]) - BUMP_CENTRE) < 0.02 * diag, top
    assert top["max_deviation"] > 0.8 * 0.01 * diag and top["mean_deviation"] > c["tolerance"]
    assert top["n_points"] >= 10 and top["area"] > 0
    assert all(r["area"] <= top["area"] for r in c["regions"])
    clean = _compare(client, ids["bracket_scan"], ids["bracket"])
    assert c["rms"] > clean["rms"] and c["within_tolerance"] < clean["within_tolerance"]
    # a tolerance above the bump: nothing left out of it; a limit on the list
    loose = _compare(client, ids["bracket_bump"], ids["bracket"], tolerance=0.05 * diag)
    assert loose["regions"] == [] and loose["within_tolerance"] == 1.0
    few = _compare(
        client, ids["bracket_bump"], ids["bracket"], tolerance=0.002 * diag, max_regions=1
    )
    assert len(few["regions"]) == 1 and few["n_regions"] >= 1


def test_per_point_deviations_as_npy(client: TestClient, pair: dict[str, Any]) -> None:
    ids = pair["ids"]
    c = _compare(client, ids["bracket_bump"], ids["bracket"])
    r = client.get(
        f"/v1/clouds/{ids['bracket_bump']}/compare/{ids['bracket']}", params={"format": "npy"}
    )
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-npy"
    rec = np.load(io.BytesIO(r.content))
    assert rec.shape == (c["n_points"],)
    assert np.sqrt(np.mean(rec["deviation"] ** 2)) == pytest.approx(c["rms"])
    # the rows are the scan's points posed in the reference's coordinates: on the bump
    # they stand out by about its height (1 % of the diagonal, 0.5 at its half radius)
    near = np.linalg.norm(rec["xyz"] - BUMP_CENTRE, axis=1) < 0.15
    assert near.sum() >= 5
    assert np.median(rec["deviation"][near]) > 0.5 * 0.01 * pair["diag"]
    assert np.median(np.abs(rec["deviation"][~near])) < c["tolerance"]
    assert len(np.unique(rec["input_index"])) == rec.shape[0]


def test_deviation_map_picture(client: TestClient, pair: dict[str, Any]) -> None:
    ids = pair["ids"]
    base = f"/v1/clouds/{ids['bracket_bump']}/render.png"
    plain = client.get(base)
    dev = client.get(base, params={"compare": ids["bracket"]})
    assert dev.status_code == 200 and dev.headers["content-type"] == "image/png"
    img = decode_png(dev.content).astype(np.int16)
    assert img.shape == decode_png(plain.content).shape
    assert float(dev.headers["X-HKS-Tolerance"]) > 0
    # red where the bump is (positive deviation): strongly red pixels exist
    red = (img[..., 0] > 170) & (img[..., 1] < 110) & (img[..., 2] < 110)
    assert red.sum() > 30
    assert_problem(client.get(base, params={"compare": "cld_00000000000000000000000000"}), 404)


def test_compare_errors(client: TestClient, pair: dict[str, Any], env: Env) -> None:
    ids = pair["ids"]
    scan, ref = ids["bracket_scan"], ids["bracket"]
    unknown = "cld_00000000000000000000000000"
    assert_problem(client.get(f"/v1/clouds/{unknown}/compare/{ref}"), 404)
    assert_problem(client.get(f"/v1/clouds/{scan}/compare/{unknown}"), 404)
    for tol in ("0", "-1", "inf", "nan", "x"):
        assert_problem(client.get(f"/v1/clouds/{scan}/compare/{ref}?tolerance={tol}"), 422)
    for pose in ("1,2,3", "2,0,0,0,0,2,0,0,0,0,2,0", ",".join(["nan"] * 12)):
        assert_problem(client.get(f"/v1/clouds/{scan}/compare/{ref}", params={"pose": pose}), 422)
    bad = upload(client, ply_bytes(shapes.sphere(10, seed=1)))  # fails: too few points
    wait_job(client, bad.json()["job_id"], env=env)
    body = assert_problem(client.get(f"/v1/clouds/{bad.json()['cloud_id']}/compare/{ref}"), 409)
    assert body["job_status"] == "failed"
