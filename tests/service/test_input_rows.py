"""Signatures for every row of the uploaded file, dropped duplicates included (issue 8)."""

from __future__ import annotations

import io

import numpy as np
from service_testkit import OFFSET, analyse

from synthetic import shapes


def test_signature_for_every_input_row(client, env) -> None:
    pts = shapes.sphere(2500, seed=31) + OFFSET
    # 200 exact duplicates of rows 0..199 appended: the cleaner drops them
    raw = np.vstack([pts, pts[:200]])
    f = analyse(client, raw, env=env)
    assert f.job["status"] == "succeeded", f.job
    cid = f.cloud_id
    meta = client.get(f"/v1/clouds/{cid}").json()
    assert meta["n_points_input"] == 2700 and meta["n_points"] == 2500

    analysed = client.get(f"/v1/clouds/{cid}/signature", params={"scales": "0,3"}).json()
    by_input = client.get(
        f"/v1/clouds/{cid}/signature", params={"scales": "0,3", "points": "input"}
    ).json()
    a = np.asarray(analysed["values"])
    b = np.asarray(by_input["values"])
    assert a.shape == (2500, 2) and b.shape == (2700, 2)
    # a duplicate row carries its twin's signature; kept rows carry their own
    assert np.array_equal(b[2500:], b[:200])
    assert np.array_equal(b[:2500], a)

    r = client.get(
        f"/v1/clouds/{cid}/signature",
        params={"scales": "0,3", "points": "input", "format": "npy"},
    )
    assert r.status_code == 200
    arr = np.load(io.BytesIO(r.content))
    assert arr.shape == (2700, 2)
    assert np.array_equal(arr, b)

    bad = client.get(f"/v1/clouds/{cid}/signature", params={"points": "all"})
    assert bad.status_code == 422
    assert bad.headers["content-type"].startswith("application/problem+json")
