"""A CAD mesh uploaded through the real app and worker: analysed on its triangles."""

from __future__ import annotations

import numpy as np
import pytest
from mesh_parts import binary_stl_bytes, box_mesh, box_samples, relative_errors
from service_testkit import OFFSET, Finished, upload, wait_job

from hks import AnalysisParams, analyze_points
from jobs.artifacts import Artifact
from jobs.errors import ArtifactMissing
from jobs.store import DirectoryStore


def test_mesh_upload_is_analysed_as_a_mesh_and_agrees_with_a_scan(client, env, cube: Finished):
    v, f = box_mesh()
    r = upload(
        client, binary_stl_bytes(v + OFFSET, f), filename="box.stl", params={"n_eigenpairs": 40}
    )
    assert r.status_code == 202, r.text
    job, _ = wait_job(client, r.json()["job_id"], env=env, timeout=180)
    assert job["status"] == "succeeded", f"{job}\n{env.worker_log()}"
    cloud = client.get(f"/v1/clouds/{r.json()['cloud_id']}").json()
    assert cloud["format"] == "stl" and cloud["source"] == "mesh"
    assert cloud["diagnostics"]["mesh"]["n_faces_input"] == 12
    # exact up to the float32 coordinates of STL (at the scanner offset, ~1e-5)
    assert abs(cloud["diagnostics"]["area"] - 2.48) < 1e-4 * 2.48
    # the same results as for points: maxima in the file's coordinates, on the part
    mx = client.get(f"/v1/clouds/{r.json()['cloud_id']}/maxima?limit=8").json()["maxima"]
    assert mx
    lo, hi = v.min(axis=0) + OFFSET, v.max(axis=0) + OFFSET
    for m in mx:
        assert np.all(np.asarray(m["xyz"]) >= lo - 1e-4) and np.all(
            np.asarray(m["xyz"]) <= hi + 1e-4
        )
        assert m["input_index"] >= -1  # -1: a vertex the refinement added
    # its spectrum against a 20k-point scan of the same part: the 4 % target
    scan = analyze_points(box_samples(20000, seed=2), AnalysisParams(n_eigenpairs=40))
    err = relative_errors(scan.eigenvalues, np.asarray(cloud["eigenvalues"]))
    assert err.mean() <= 0.04, err
    # and a point cloud says so
    assert client.get(f"/v1/clouds/{cube.cloud_id}").json()["source"] == "points"
    # its triangles are stored over its analysed vertices (compare's mesh reference)
    store = DirectoryStore(env.data_dir)
    mesh_id = r.json()["cloud_id"]
    faces = np.asarray(store.open_array(mesh_id, Artifact.MESH_FACES))
    n = np.asarray(store.open_array(mesh_id, Artifact.POINTS)).shape[0]
    assert faces.ndim == 2 and faces.shape[1] == 3 and faces.shape[0] >= 12
    assert faces.min() >= 0 and faces.max() < n
    with pytest.raises(ArtifactMissing):
        store.open_array(cube.cloud_id, Artifact.MESH_FACES)


def test_mesh_files_that_lie_are_refused_with_the_reason(client, env):
    v, f = box_mesh()
    good = binary_stl_bytes(v, f)
    # a header that declares more triangles than the server's point limit: 422 at once
    huge = good[:80] + (10**9).to_bytes(4, "little") + good[84:]
    r = upload(client, huge, filename="huge.stl")
    assert r.status_code == 422, r.text
    assert "declares 1000000000 triangles" in r.json()["detail"]
    # a count that does not fit the size: the job fails with the reason, no retry
    r = upload(client, good[:-7], filename="cut.stl")
    assert r.status_code == 202, r.text
    job, _ = wait_job(client, r.json()["job_id"], env=env)
    assert job["status"] == "failed"
    assert job["error"]["code"] == "invalid_cloud"
    assert (
        "declares 12 triangles, which needs 684 bytes, but the file has 677"
        in (job["error"]["detail"])
    )
