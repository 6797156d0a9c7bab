"""Isolation between tenants (issue 13, item 6), over the real app, Redis and workers.

Keys of two tenants (factories ``north`` and ``south``), a reader of ``north``
and an admin.  A station sees, changes and deletes only its tenant's clouds:
another tenant's id answers 404 on every route, exactly like an id that does not
exist; listings, ``similar``, ``embedding`` and ``classify`` see only the
tenant's library; a reader reads but cannot write; Idempotency-Keys are per
client, so the same (predictable) key from two stations names two uploads.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from service_testkit import MAX_UPLOAD, Env, assert_problem, ply_bytes, wait_job

from service.app import create_app
from service.auth import KeyRing, hash_key
from service.settings import Settings
from synthetic import shapes

REPO = Path(__file__).resolve().parents[2]
#: enough eigenpairs for a global descriptor (similar, embedding, classify)
PARAMS = {"n_eigenpairs": 40, "n_scales": 16}
KEYS = {"north-1": "k-north-1", "north-r": "k-north-r", "south-1": "k-south-1", "ops": "k-ops"}
ENTRIES = (
    f"north-1:{hash_key('k-north-1')}:north:station,"
    f"north-r:{hash_key('k-north-r')}:north:reader,"
    f"south-1:{hash_key('k-south-1')}:south:station,"
    f"ops:{hash_key('k-ops')}:ops:admin"
)


def _h(name: str) -> dict[str, str]:
    return {"X-API-Key": KEYS[name]}


@pytest.fixture(scope="module")
def tc(env: Env, workers: object) -> Iterator[TestClient]:
    s = Settings(
        REDIS_URL=env.redis_url,
        DATA_DIR=env.data_dir,
        MAX_UPLOAD_BYTES=MAX_UPLOAD,
        API_KEYS=ENTRIES,
        REQUIRE_API_KEYS=True,
        JOB_RETRIES=1,
    )
    with TestClient(create_app(s)) as c:
        yield c


def _upload(c: TestClient, who: str, pts: Any, name: str, **headers: str) -> Any:
    return c.post(
        "/v1/clouds",
        files={"file": (f"{name}.ply", ply_bytes(pts))},
        data={"params": json.dumps(PARAMS), "name": name, "labels": json.dumps([name])},
        headers={**_h(who), **headers},
    )


@pytest.fixture(scope="module")
def clouds(tc: TestClient, env: Env) -> dict[str, dict[str, str]]:
    made: dict[str, dict[str, str]] = {}
    for who, name, pts in (
        ("north-1", "north-cube", shapes.cube(1500, seed=41)),
        ("north-1", "north-sphere", shapes.sphere(1500, seed=42)),
        ("south-1", "south-cube", shapes.cube(1500, seed=43)),
        ("south-1", "south-sphere", shapes.sphere(1500, seed=44)),
    ):
        r = _upload(tc, who, pts, name)
        assert r.status_code == 202, r.text
        made[name] = r.json()
    for name, m in made.items():
        who = "north-1" if name.startswith("north") else "south-1"
        job = _wait(tc, who, m["job_id"], env)
        assert job["status"] == "succeeded", f"{name}: {job}\n{env.worker_log()}"
    return made


def _wait(c: TestClient, who: str, job_id: str, env: Env) -> dict[str, Any]:
    c.headers.update(_h(who))
    try:
        job, _ = wait_job(c, job_id, timeout=240, poll=0.2, env=env)
    finally:
        c.headers.pop("X-API-Key", None)
    return job


def test_keys_file_format_old_and_new() -> None:
    ring = KeyRing.parse(f"old:{hash_key('a')}\nnew:{hash_key('b')}:north:reader")
    old, new = ring.lookup("a"), ring.lookup("b")
    assert old is not None and (old.tenant, old.role.value) == ("default", "station")
    assert new is not None and (new.tenant, new.role.value) == ("north", "reader")
    for bad in (f"x:{hash_key('c')}:north:king", f"x:{hash_key('c')}:no/pe:station"):
        with pytest.raises(ValueError):
            KeyRing.parse(bad)


def test_another_tenants_cloud_is_not_found_on_every_route(
    tc: TestClient, clouds: dict[str, dict[str, str]]
) -> None:
    theirs = clouds["north-cube"]
    cid, jid = theirs["cloud_id"], theirs["job_id"]
    mine = clouds["south-cube"]["cloud_id"]
    south = _h("south-1")
    # the owner reads them all
    reads = [
        f"/v1/clouds/{cid}",
        f"/v1/clouds/{cid}/points",
        f"/v1/clouds/{cid}/signature?scales=0",
        f"/v1/clouds/{cid}/maxima",
        f"/v1/clouds/{cid}/maxima?kind=persistent",
        f"/v1/clouds/{cid}/render.png?width=64&height=64",
        f"/v1/clouds/{cid}/view",
        f"/v1/clouds/{cid}/highlights",
        f"/v1/clouds/{cid}/segments",
        f"/v1/clouds/{cid}/segments?n_segments=3",
        f"/v1/clouds/{cid}/similar",
        f"/v1/clouds/{cid}/similar?mode=partial",
        f"/v1/clouds/{cid}/classify",
        f"/v1/clouds/{cid}/labels",
        f"/v1/jobs/{jid}",
    ]
    for path in reads:
        assert tc.get(path, headers=_h("north-1")).status_code == 200, path
    # another tenant's station: the same answer as for an id that does not exist
    missing = "cld_" + "0" * len(cid[4:])
    for path in reads:
        r = tc.get(path, headers=south)
        body = assert_problem(r, 404)
        ghost = assert_problem(tc.get(path.replace(cid, missing), headers=south), 404)
        if jid not in path:
            assert body["type"] == ghost["type"], path
    for body in (
        {"a": mine, "b": cid},
        {"a": cid, "b": mine},
        {"a": mine, "b": cid, "mode": "partial"},
    ):
        assert_problem(tc.post("/v1/similarity", json=body, headers=south), 404)
    assert_problem(tc.patch(f"/v1/clouds/{cid}", json={"labels": ["x"]}, headers=south), 404)
    assert_problem(tc.patch(f"/v1/clouds/{cid}", json={"pinned": True}, headers=south), 404)
    assert_problem(tc.delete(f"/v1/clouds/{cid}", headers=south), 404)
    assert_problem(tc.delete(f"/v1/jobs/{jid}", headers=south), 404)
    # nothing of it changed
    r = tc.get(f"/v1/clouds/{cid}/labels", headers=_h("north-1"))
    assert r.json() == {"cloud_id": cid, "labels": ["north-cube"], "pinned": False}


def test_listing_and_library_are_the_tenants_own(
    tc: TestClient, clouds: dict[str, dict[str, str]]
) -> None:
    north = {clouds[n]["cloud_id"] for n in ("north-cube", "north-sphere")}
    south = {clouds[n]["cloud_id"] for n in ("south-cube", "south-sphere")}
    listed = {
        c["cloud_id"] for c in tc.get("/v1/clouds?limit=500", headers=_h("south-1")).json()["data"]
    }
    assert south <= listed and not (listed & north)
    sim = tc.get(
        f"/v1/clouds/{clouds['south-cube']['cloud_id']}/similar?limit=100", headers=_h("south-1")
    )
    assert sim.status_code == 200, sim.text
    got = {r["cloud_id"] for r in sim.json()["results"]}
    assert got == south - {clouds["south-cube"]["cloud_id"]}, sim.json()
    assert all(not r["name"].startswith("north") for r in sim.json()["results"])
    part = tc.get(
        f"/v1/clouds/{clouds['south-cube']['cloud_id']}/similar?mode=partial&limit=100",
        headers=_h("south-1"),
    )
    assert part.status_code == 200, part.text
    assert {r["cloud_id"] for r in part.json()["results"]} <= south
    emb = tc.get("/v1/embedding", headers=_h("south-1")).json()
    assert {p["cloud_id"] for p in emb["points"]} == south
    cls = tc.get(f"/v1/clouds/{clouds['south-cube']['cloud_id']}/classify", headers=_h("south-1"))
    assert {n["cloud_id"] for n in cls.json()["neighbors"]} <= south
    # the same embedding for north, its own rows
    emb_n = tc.get("/v1/embedding", headers=_h("north-r")).json()
    assert {p["cloud_id"] for p in emb_n["points"]} == north
    # an admin sees every tenant's clouds
    listed = {
        c["cloud_id"] for c in tc.get("/v1/clouds?limit=500", headers=_h("ops")).json()["data"]
    }
    assert north | south <= listed
    assert tc.get(f"/v1/clouds/{next(iter(north))}", headers=_h("ops")).status_code == 200


def test_reader_reads_but_cannot_write(tc: TestClient, clouds: dict[str, dict[str, str]]) -> None:
    cid = clouds["north-sphere"]["cloud_id"]
    reader = _h("north-r")
    assert tc.get(f"/v1/clouds/{cid}", headers=reader).status_code == 200
    other = clouds["north-cube"]["cloud_id"]
    assert tc.post("/v1/similarity", json={"a": cid, "b": other}, headers=reader).status_code == 200
    r = tc.post(
        "/v1/clouds",
        files={"file": ("s.ply", ply_bytes(shapes.sphere(500, seed=45)))},
        headers=reader,
    )
    assert_problem(r, 403)
    assert_problem(tc.delete(f"/v1/clouds/{cid}", headers=reader), 403)
    assert_problem(tc.patch(f"/v1/clouds/{cid}", json={"labels": []}, headers=reader), 403)
    job = clouds["north-sphere"]["job_id"]
    assert_problem(tc.delete(f"/v1/jobs/{job}", headers=reader), 403)
    assert tc.get(f"/v1/clouds/{cid}", headers=reader).status_code == 200


def test_idempotency_keys_do_not_collide_across_clients(tc: TestClient, env: Env) -> None:
    pts = shapes.sphere(600, seed=46)
    a = _upload(tc, "north-1", pts, "same", **{"Idempotency-Key": "station-3/cube-17"})
    assert a.status_code == 202, a.text
    # another tenant's station sends the same key (and even the same file):
    # a new upload of its own, not a replay that would hand it the first one's ids
    b = _upload(tc, "south-1", pts, "same", **{"Idempotency-Key": "station-3/cube-17"})
    assert b.status_code == 202, b.text
    assert "idempotent-replayed" not in b.headers
    assert b.json()["cloud_id"] != a.json()["cloud_id"]
    # the key still replays for the client that sent it first
    again = _upload(tc, "north-1", pts, "same", **{"Idempotency-Key": "station-3/cube-17"})
    assert again.headers.get("idempotent-replayed") == "true"
    assert again.json()["cloud_id"] == a.json()["cloud_id"]
    # without a key, the same file is deduplicated per client only: south's own
    # upload answers south's cloud, never north's
    c = _upload(tc, "south-1", pts, "same")
    assert c.status_code == 202 and c.json()["cloud_id"] == b.json()["cloud_id"]
    assert c.headers.get("deduplicated") == "true"
    for who, r in (("north-1", a), ("south-1", b)):
        assert tc.delete(f"/v1/clouds/{r.json()['cloud_id']}", headers=_h(who)).status_code == 204


def test_auth_tool_new_list_revoke(tmp_path: Path) -> None:
    keys = tmp_path / "keys"

    def tool(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "service.auth", *args],
            cwd=REPO,
            capture_output=True,
            text=True,
            check=False,
        )

    made = tool("new", "line-4", "--tenant", "north", "--role", "station", "--file", str(keys))
    assert made.returncode == 0, made.stderr
    key = made.stdout.split("shown once):", 1)[1].split()[0]
    assert oct(keys.stat().st_mode & 0o777) == "0o600"
    assert tool("new", "line-4", "--file", str(keys)).returncode == 1  # names are unique
    assert (
        tool(
            "new", "viewer", "--tenant", "north", "--role", "reader", "--file", str(keys)
        ).returncode
        == 0
    )
    listed = tool("list", "--file", str(keys)).stdout
    assert (
        "line-4\ttenant=north\trole=station" in listed
        and "viewer\ttenant=north\trole=reader" in listed
    )
    assert key not in keys.read_text()  # only the hash is stored
    entry = KeyRing.parse(None, keys).lookup(key)
    assert entry is not None and entry.name == "line-4"
    assert tool("revoke", "line-4", "--file", str(keys)).returncode == 0
    assert KeyRing.parse(None, keys).lookup(key) is None
    assert "line-4" not in tool("list", "--file", str(keys)).stdout
