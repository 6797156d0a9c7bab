"""The partial-matching index of the API's library cache, over the real app, Redis
and workers: clouds added and deleted reach it, a tenant's scan votes only among
its tenant's clouds, and the same query gives the same answer; the index entries
are the ones the worker stored, and an API process makes them itself (the same
answer) for clouds stored without one."""

from __future__ import annotations

import json
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from numpy.lib.recfunctions import drop_fields
from service_testkit import MAX_UPLOAD, Env, ply_bytes, wait_job

from jobs.artifacts import Artifact
from jobs.store import DirectoryStore
from service.app import create_app
from service.auth import hash_key
from service.library_cache import LibraryCache
from service.settings import Settings
from synthetic import csg
from synthetic.scanner import apply, random_pose
from synthetic.scans import plane_cut

PARAMS = {"n_eigenpairs": 40, "n_scales": 24}
KEYS = {"north": "k-north-ix", "south": "k-south-ix", "west": "k-west-ix", "east": "k-east-ix"}
ENTRIES = ",".join(f"{who}-ix:{hash_key(k)}:{who}-ix:station" for who, k in KEYS.items())


def _settings(env: Env) -> Settings:
    return Settings(
        REDIS_URL=env.redis_url,
        DATA_DIR=env.data_dir,
        MAX_UPLOAD_BYTES=MAX_UPLOAD,
        API_KEYS=ENTRIES,
        REQUIRE_API_KEYS=True,
        JOB_RETRIES=1,
    )


@pytest.fixture(scope="module")
def tc(env: Env, workers: object) -> Iterator[TestClient]:
    with TestClient(create_app(_settings(env))) as c:
        yield c


def _library(c: TestClient) -> LibraryCache:
    lib: LibraryCache = c.app.state.hks.library  # type: ignore[attr-defined]
    return lib


def _analyse(c: TestClient, env: Env, who: str, pts: np.ndarray, name: str) -> str:
    return _analyse_all(c, env, [(who, pts, name)])[0]


def _analyse_all(c: TestClient, env: Env, clouds: list[tuple[str, np.ndarray, str]]) -> list[str]:
    """Upload every ``(tenant, points, name)`` first, then wait for each: the two
    workers analyse them side by side; their cloud ids, in order."""
    started = []
    for who, pts, name in clouds:
        r = c.post(
            "/v1/clouds",
            files={"file": (f"{name}.ply", ply_bytes(pts))},
            data={"params": json.dumps(PARAMS), "name": name},
            headers={"X-API-Key": KEYS[who]},
        )
        assert r.status_code == 202, r.text
        started.append((who, name, r.json()))
    for who, name, body in started:
        c.headers.update({"X-API-Key": KEYS[who]})
        try:
            job, _ = wait_job(c, body["job_id"], timeout=300, poll=0.2, env=env)
        finally:
            c.headers.pop("X-API-Key", None)
        assert job["status"] == "succeeded", f"{name}: {job}\n{env.worker_log()}"
    return [str(body["cloud_id"]) for _, _, body in started]


def _similar(c: TestClient, who: str, cloud_id: str) -> list[dict[str, Any]]:
    r = c.get(
        f"/v1/clouds/{cloud_id}/similar",
        params={"mode": "partial"},
        headers={"X-API-Key": KEYS[who]},
    )
    assert r.status_code == 200, r.text
    results: list[dict[str, Any]] = r.json()["results"]
    return results


def _part(family: str, seed: int) -> np.ndarray:
    canon = csg.sample_part(csg.part(family, 0), 3000, seed=seed, pose=False)
    return apply(random_pose(np.random.default_rng(seed), 3.0), canon)


@pytest.mark.slow
def test_index_follows_adds_deletes_and_tenants(tc: TestClient, env: Env) -> None:
    scan_pts = plane_cut(_part("l_bracket", 3), 0.3, seed=4)
    bracket, flange, other, scan = _analyse_all(
        tc,
        env,
        [
            ("north", _part("l_bracket", 1), "bracket"),
            ("north", _part("flange", 2), "flange"),
            # the same bracket in another tenant's library: never a hit for north
            ("south", _part("l_bracket", 1), "south-bracket"),
            ("north", scan_pts, "scan"),
        ],
    )

    first = _similar(tc, "north", scan)
    ids = [h["cloud_id"] for h in first]
    assert ids[0] == bracket and first[0]["pose"] is not None, first
    assert other not in ids and scan not in ids
    # the same query again (the index now cached): the same answer, bit for bit
    assert _similar(tc, "north", scan) == first

    # a cloud added after the index was built is found by the next query
    again = _analyse(tc, env, "north", _part("l_bracket", 5), "bracket-2")
    ids = [h["cloud_id"] for h in _similar(tc, "north", scan)]
    assert again in ids[:2] and bracket in ids[:2] and other not in ids, ids

    # deleted clouds leave it
    for cid in (bracket, again):
        r = tc.delete(f"/v1/clouds/{cid}", headers={"X-API-Key": KEYS["north"]})
        assert r.status_code in (200, 202, 204), r.text
    left = _similar(tc, "north", scan)
    ids = [h["cloud_id"] for h in left]
    assert bracket not in ids and again not in ids and other not in ids, ids
    assert all(h["cloud_id"] == flange for h in left), left

    # south's scan of the bracket finds south's bracket, never north's flange
    south_scan = _analyse(tc, env, "south", scan_pts, "south-scan")
    hits = _similar(tc, "south", south_scan)
    assert [h["cloud_id"] for h in hits] == [other], hits


@pytest.mark.slow
def test_the_index_reads_the_entries_the_worker_stored_and_makes_missing_ones_alike(
    tc: TestClient, env: Env
) -> None:
    # its own tenant: the other test's clouds are not in this library
    bracket, flange, scan = _analyse_all(
        tc,
        env,
        [
            ("west", _part("l_bracket", 1), "w-bracket"),
            ("west", _part("flange", 2), "w-flange"),
            ("west", plane_cut(_part("l_bracket", 3), 0.3, seed=4), "w-scan"),
        ],
    )
    store = DirectoryStore(env.data_dir)
    stored = {cid: store.array_path(cid, Artifact.PART_INDEX) for cid in (bracket, flange, scan)}
    assert all(p.is_file() for p in stored.values()), stored

    lib = _library(tc)
    read, made = lib.entries_read, lib.entries_made
    q_read, q_made = lib.queries_read, lib.queries_made
    first = _similar(tc, "west", scan)
    assert first[0]["cloud_id"] == bracket and first[0]["pose"] is not None, first
    # both library clouds' entries came from the store; none was made by the API
    assert (lib.entries_read - read, lib.entries_made - made) == (2, 0)
    # and the scan's query descriptors were cut from its own stored entry
    assert (lib.queries_read - q_read, lib.queries_made - q_made) == (1, 0)

    # clouds analysed before the worker stored entries: a new API process makes them
    # (the library's entries and the scan's query descriptors), and answers the
    # same, bit for bit; it stores the entries it made, the worker's own bytes
    worker_made = {cid: p.read_bytes() for cid, p in stored.items()}
    for p in stored.values():
        p.unlink()
    with TestClient(create_app(_settings(env))) as fresh:
        assert _similar(fresh, "west", scan) == first
        assert (_library(fresh).entries_read, _library(fresh).entries_made) == (0, 2)
        assert _library(fresh).entries_stored == 2
        assert (_library(fresh).queries_read, _library(fresh).queries_made) == (0, 1)
    for cid in (bracket, flange):
        assert stored[cid].read_bytes() == worker_made[cid], cid
    assert not stored[scan].exists()  # the scan's own entry was not needed
    assert not [p for p in store.clouds.rglob(".*") if p.name.endswith(".tmp")]

    # the next process (or another replica) reads them: none made again
    with TestClient(create_app(_settings(env))) as later:
        assert _similar(later, "west", scan) == first
        lib = _library(later)
        assert (lib.entries_read, lib.entries_made, lib.entries_stored) == (2, 0, 0)

        # a query with the view from before a delete makes no entry for the
        # deleted cloud and never recreates its directory
        state = later.app.state.hks  # type: ignore[attr-defined]
        snap = lib.snapshot(state.redis)
        view = snap.view(snap.tenants[snap.index[scan]])
        stored[flange].unlink()
        r = later.delete(f"/v1/clouds/{flange}", headers={"X-API-Key": KEYS["west"]})
        assert r.status_code in (200, 202, 204), r.text
        index = LibraryCache().part_index(state.store, view)
        assert sorted(index.keys) == sorted([bracket, scan]), index.keys
        assert not (store.clouds / flange).exists()


@pytest.mark.slow
def test_entries_stored_without_their_views_get_them_lazily_once_and_answer_the_same(
    tc: TestClient, env: Env
) -> None:
    """A library analysed before index entries carried their model's views (what
    the coarse check and the ranking read of each checked model): a new API
    process indexes the entries as they are, makes the views of the models its
    query checks only, answers the same, bit for bit, and stores those entries
    with them, the worker's own bytes; two processes at once store the same bytes;
    the next process reads them; a re-analysis meanwhile keeps its own entry."""
    bracket, flange, small, scan = _analyse_all(
        tc,
        env,
        [
            ("east", _part("l_bracket", 1), "e-bracket"),
            ("east", _part("flange", 2), "e-flange"),
            # a part too small to hold the scan: indexed, never voted for, so never checked
            ("east", _part("hex_nut", 6) * 0.2, "e-small"),
            ("east", plane_cut(_part("l_bracket", 3), 0.3, seed=4), "e-scan"),
        ],
    )
    store = DirectoryStore(env.data_dir)
    clouds = (bracket, flange, small, scan)
    stored = {cid: store.array_path(cid, Artifact.PART_INDEX) for cid in clouds}
    first = _similar(tc, "east", scan)
    assert first[0]["cloud_id"] == bracket and first[0]["pose"] is not None, first
    assert _library(tc).views_stored == 0  # the worker stored them
    # every listed hit was shortlisted and, with so few, checked (hks.partial.CHECKED);
    # the small part is not among them (nor, here, the flange: no vote)
    checked = {h["cloud_id"] for h in first}
    assert bracket in checked and small not in checked, first
    unchecked = len(clouds) - len(checked)  # the scan's own entry among them

    worker_made = {cid: p.read_bytes() for cid, p in stored.items()}
    legacy: dict[str, bytes] = {}
    for cid, p in stored.items():
        rec = np.load(p)
        assert "views" in (rec.dtype.names or ())
        old = drop_fields(rec, ["view_params", "view_points", "views"], usemask=False)
        np.save(p, old, allow_pickle=False)
        legacy[cid] = p.read_bytes()
    # two API processes (replicas) meet the old library at once
    with (
        TestClient(create_app(_settings(env))) as one,
        TestClient(create_app(_settings(env))) as two,
        ThreadPoolExecutor(2) as pool,
    ):
        answers = list(pool.map(lambda c: _similar(c, "east", scan), (one, two)))
        assert answers == [first, first]
        for c in (one, two):
            lib = _library(c)
            assert (lib.entries_read, lib.entries_made) == (3, 0)
            # the views of the checked models only: made in the query, stored after it
            assert lib.views_stored == len(checked)
            # left without: the unchecked models and the scan (its entry read for
            # its query descriptors only, no model of this query)
            assert lib.entries_without_views == unchecked
        # the next query of the process: nothing made or stored again
        assert _similar(one, "east", scan) == first
        lib = _library(one)
        assert (lib.views_stored, lib.entries_without_views) == (len(checked), unchecked)
    for cid in clouds:
        want = worker_made[cid] if cid in checked else legacy[cid]
        assert stored[cid].read_bytes() == want, cid
    assert not [p for p in store.clouds.rglob(".*") if p.name.endswith(".tmp")]

    with TestClient(create_app(_settings(env))) as later:
        assert _similar(later, "east", scan) == first
        lib = _library(later)
        assert (lib.entries_read, lib.views_stored, lib.entries_without_views) == (3, 0, unchecked)

        # a re-analysis of the bracket stored another entry (its own views) while
        # this process held the old one without views: the views a query then made
        # of the old one are not stored over the new entry
        stored[bracket].write_bytes(legacy[bracket])
        state = later.app.state.hks  # type: ignore[attr-defined]
        cache = LibraryCache()
        snap = cache.snapshot(state.redis)
        index = cache.part_index(state.store, snap.view(snap.tenants[snap.index[scan]]))
        assert cache.entries_without_views == unchecked + 1
        stored[bracket].write_bytes(worker_made[small])  # another cloud's sample
        index.entry(bracket).views()  # a query checked it
        assert cache.store_views(state.store) == 0
        assert stored[bracket].read_bytes() == worker_made[small]
        assert cache.entries_without_views == unchecked
