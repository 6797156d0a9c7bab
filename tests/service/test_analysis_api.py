"""Shape analysis over the real app, a real Redis and real workers (issue 4).

One small library is analysed once for the module (uploads run in parallel on the
session's two workers): two resampled, rotated, permuted cubes and a third
unlabelled one, two spheres, a flat plate, and a cube cropped by a plane.
"""

from __future__ import annotations

import itertools
import json
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_testkit import Env, assert_problem, ply_bytes, upload, wait_job

from synthetic import shapes

#: a global descriptor needs 30 non-zero eigenvalues
PARAMS = {"n_eigenpairs": 40, "n_scales": 24}
N = 2500
CORNERS = np.array(list(itertools.product([-1.0, 1.0], repeat=3)))


def _rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _posed(points: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (points @ _rotation(seed).T)[rng.permutation(points.shape[0])] + rng.normal(0, 5, 3)


@pytest.fixture(scope="module")
def lib(client: TestClient, env: Env) -> dict[str, str]:
    """name -> cloud id, every job succeeded."""
    cube = shapes.cube(N, seed=11)
    crop = shapes.cube(N, seed=12)
    clouds: dict[str, tuple[np.ndarray, list[str] | None]] = {
        "cube": (cube, ["box"]),
        "cube_posed": (_posed(shapes.cube(N, seed=13), 1), ["box"]),
        "cube_query": (_posed(shapes.cube(N, seed=14), 2), None),
        "sphere": (shapes.sphere(N, seed=15), ["round"]),
        "sphere2": (_posed(shapes.sphere(N, seed=16), 3), ["round"]),
        "plate": (shapes.box(N, size=(2.6, 2.0, 0.4), seed=17), ["plate"]),
        "cube_cut": (crop[crop[:, 0] < 0.6], None),
    }
    jobs: dict[str, str] = {}
    ids: dict[str, str] = {}
    for name, (pts, labels) in clouds.items():
        extra = {"labels": json.dumps(labels)} if labels else {}
        r = client.post(
            "/v1/clouds",
            files={"file": (f"{name}.ply", ply_bytes(pts))},
            data={"params": json.dumps(PARAMS), "name": name, **extra},
        )
        assert r.status_code == 202, r.text
        jobs[name], ids[name] = r.json()["job_id"], r.json()["cloud_id"]
    for name, job_id in jobs.items():
        job, _ = wait_job(client, job_id, timeout=240, poll=0.2, env=env)
        assert job["status"] == "succeeded", f"{name}: {job}\n{env.worker_log()}"
    return ids


def _get(client: TestClient, path: str, **params: Any) -> Any:
    r = client.get(path, params=params)
    assert r.status_code == 200, r.text
    return r.json()


def test_persistent_maxima_at_cube_corners(client: TestClient, lib: dict[str, str]) -> None:
    body = _get(client, f"/v1/clouds/{lib['cube']}/maxima", kind="persistent", limit=8)
    assert body["kind"] == "persistent"
    rows = body["maxima"]
    assert len(rows) == 8
    assert rows[0]["persistence"] is None  # the global maximum: infinite
    assert all(r["persistence"] is None or r["persistence"] >= 0 for r in rows)
    hit = set()
    for r in rows:
        for key in ("xyz", "refined_xyz"):
            if r[key] is None:
                continue
            d = np.linalg.norm(CORNERS - np.asarray(r[key]), axis=1)
            assert d.min() < 0.15, (key, r)
        hit.add(int(np.argmin(np.linalg.norm(CORNERS - np.asarray(r["xyz"]), axis=1))))
        assert r["scale_range"] is None or r["scale_range"][0] <= r["scale_range"][1]
    assert len(hit) == 8  # one maximum per corner
    # the 9th is far less persistent: the gap cut keeps exactly the corners
    gap = _get(client, f"/v1/clouds/{lib['cube']}/maxima", kind="persistent", cut="gap")
    assert len(gap["maxima"]) == 8
    all_rows = _get(client, f"/v1/clouds/{lib['cube']}/maxima", kind="persistent", limit=9)
    if len(all_rows["maxima"]) > 8:  # a smooth, noiseless cube may have no 9th at all
        assert all_rows["maxima"][8]["persistence"] < 0.2 * rows[7]["persistence"]
    # a threshold (relative to the value range) cuts as well
    thr = _get(
        client,
        f"/v1/clouds/{lib['cube']}/maxima",
        kind="persistent",
        min_persistence=0.2,
        relative="true",
    )
    assert len(thr["maxima"]) == 8


def test_highlights_quantile(client: TestClient, lib: dict[str, str]) -> None:
    body = _get(client, f"/v1/clouds/{lib['cube']}/highlights", quantile=0.95)
    assert 0.03 * N < body["count"] < 0.07 * N
    vals = [p["value"] for p in body["points"]]
    assert vals == sorted(vals, reverse=True) and min(vals) > body["threshold"]
    # at large t the hottest points are near the corners
    d = np.linalg.norm(np.asarray([p["xyz"] for p in body["points"]])[:, None] - CORNERS, axis=2)
    assert np.median(d.min(axis=1)) < 0.6
    times = _get(client, f"/v1/clouds/{lib['cube']}")["times"]
    t = float(np.sqrt(times[3] * times[4]))
    mid = _get(client, f"/v1/clouds/{lib['cube']}/highlights", t=t, interpolate="true")
    assert mid["interpolated"] and mid["scales"] == [3, 4]


def test_similar_ranks_resampled_copy_first(client: TestClient, lib: dict[str, str]) -> None:
    body = _get(client, f"/v1/clouds/{lib['cube']}/similar", limit=3)
    assert body["query"] == lib["cube"] and body["library_size"] >= 6
    first = body["results"][0]["cloud_id"]
    assert first in (lib["cube_posed"], lib["cube_query"]), body
    assert all(r["cloud_id"] != lib["cube"] for r in body["results"])
    d = [r["distance"] for r in body["results"]]
    assert d == sorted(d)
    si = _get(client, f"/v1/clouds/{lib['sphere']}/similar", limit=1, scale_invariant="true")
    assert si["results"][0]["cloud_id"] == lib["sphere2"]
    part = _get(client, f"/v1/clouds/{lib['cube_cut']}/similar", mode="partial", limit=3)
    assert part["mode"] == "partial" and part["results"]


def test_similarity_partial_correspondences(client: TestClient, lib: dict[str, str]) -> None:
    r = client.post(
        "/v1/similarity", json={"a": lib["cube_cut"], "b": lib["cube"], "mode": "partial"}
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["distance"] is not None and body["distance"] >= 0
    assert body["correspondences"]
    for c in body["correspondences"]:
        assert 0 < c["score"] <= 1
        assert {"a_index", "b_index", "a_input_index", "b_xyz"} <= c.keys()
    g = client.post("/v1/similarity", json={"a": lib["cube"], "b": lib["cube_posed"]})
    assert g.status_code == 200, g.text
    far = client.post("/v1/similarity", json={"a": lib["cube"], "b": lib["sphere"]}).json()
    assert g.json()["distance"] < far["distance"]


def test_segments_cover_all_points(client: TestClient, lib: dict[str, str]) -> None:
    body = _get(client, f"/v1/clouds/{lib['cube']}/segments")
    n = _get(client, f"/v1/clouds/{lib['cube']}")["n_points"]
    labels = np.asarray(body["labels"])
    assert body["source"] == "precomputed" and labels.shape == (n,)
    k = len(body["segments"])
    assert k >= 2 and labels.min() == 0 and labels.max() == k - 1
    assert sum(s["size"] for s in body["segments"]) == n
    assert body["segments"][0]["persistence"] is None
    custom = _get(client, f"/v1/clouds/{lib['cube']}/segments", n_segments=2)
    assert custom["source"] == "computed" and len(custom["labels"]) == n
    assert len(custom["segments"]) == 2


def test_embedding_and_classify(client: TestClient, lib: dict[str, str]) -> None:
    emb = _get(client, "/v1/embedding", dim=3, method="mds")
    ids = [p["cloud_id"] for p in emb["points"]]
    assert set(lib.values()) <= set(ids) and len(ids) == len(set(ids))
    assert all(len(p["coords"]) == 3 for p in emb["points"])
    iso = _get(client, "/v1/embedding", dim=2, method="isomap")
    assert len(iso["points"]) == len(ids)
    pred = _get(client, f"/v1/clouds/{lib['cube_query']}/classify", k=3)
    assert pred["label"] == "box", pred
    # labels: set by PATCH, shown by the library, cleared by []
    r = client.patch(f"/v1/clouds/{lib['cube_cut']}", json={"labels": ["box", "partial"]})
    assert r.status_code == 200 and r.json()["labels"] == ["box", "partial"]
    sim = _get(client, f"/v1/clouds/{lib['cube']}/similar", limit=10)
    got = {x["cloud_id"]: x["labels"] for x in sim["results"]}
    assert got[lib["cube_cut"]] == ["box", "partial"]
    assert client.patch(f"/v1/clouds/{lib['cube_cut']}", json={"labels": []}).json()["labels"] == []


def test_analysis_error_paths(client: TestClient, lib: dict[str, str], env: Env) -> None:
    unknown = "cld_" + "0" * 26
    for path in ("similar", "segments", "highlights", "classify"):
        assert_problem(client.get(f"/v1/clouds/{unknown}/{path}"), 404)
    assert_problem(client.get(f"/v1/clouds/{unknown}/maxima", params={"kind": "persistent"}), 404)
    assert_problem(client.patch(f"/v1/clouds/{unknown}", json={"labels": ["x"]}), 404)
    assert_problem(client.post("/v1/similarity", json={"a": unknown, "b": lib["cube"]}), 404)
    cid = lib["cube"]
    assert_problem(client.get(f"/v1/clouds/{cid}/highlights", params={"quantile": 1.5}), 422)
    assert_problem(client.get(f"/v1/clouds/{cid}/similar", params={"mode": "nope"}), 422)
    assert_problem(client.get("/v1/embedding", params={"dim": 4}), 422)
    assert_problem(
        client.get(f"/v1/clouds/{cid}/segments", params={"threshold": 1, "n_segments": 2}), 422
    )
    assert_problem(client.patch(f"/v1/clouds/{cid}", json={"labels": [""]}), 422)
    assert_problem(client.post("/v1/similarity", json={"a": cid}), 422)
    bad = upload(client, ply_bytes(shapes.sphere(500, seed=1)), params=PARAMS)
    r = client.post(
        "/v1/clouds",
        files={"file": ("x.ply", ply_bytes(shapes.sphere(500, seed=2)))},
        data={"params": json.dumps(PARAMS), "labels": "not json"},
    )
    assert_problem(r, 422)
    # not ready yet (or just finished): 409 while queued/running
    job = bad.json()
    first = client.get(f"/v1/clouds/{job['cloud_id']}/similar")
    if first.status_code != 200:
        assert_problem(first, 409)
    wait_job(client, job["job_id"], env=env)
    # too few eigenpairs for a descriptor: the job succeeds, similar answers 409
    few = upload(client, ply_bytes(shapes.sphere(800, seed=3)), params={"n_eigenpairs": 20})
    j, _ = wait_job(client, few.json()["job_id"], env=env, poll=0.2)
    assert j["status"] == "succeeded", j
    assert_problem(client.get(f"/v1/clouds/{few.json()['cloud_id']}/similar"), 409)
    # a deleted cloud leaves the library
    assert client.delete(f"/v1/clouds/{job['cloud_id']}").status_code == 204
    emb = _get(client, "/v1/embedding")
    assert job["cloud_id"] not in {p["cloud_id"] for p in emb["points"]}
