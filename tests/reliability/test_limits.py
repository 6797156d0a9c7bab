"""Authentication, admission bounds, deduplication, idempotency and the work-horse sandbox."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import time
from typing import Any

import pytest
from fastapi.testclient import TestClient
from make_corpus import FAST
from service_testkit import Env, assert_problem, ply_bytes, wait_job

from service.app import create_app
from service.auth import KeyRing, hash_key, load_ring
from service.settings import Settings
from synthetic import shapes

KEY_A = "hks_test-key-of-station-a-0123456789abcdef"
KEY_B = "hks_test-key-of-station-b-0123456789abcdef"


def _post(client: TestClient, data: bytes, headers: dict[str, str] | None = None) -> Any:
    return client.post(
        "/v1/clouds",
        files={"file": ("p.ply", data)},
        data={"params": json.dumps(FAST)},
        headers=headers or {},
    )


@pytest.fixture(scope="module")
def keyed(env: Env, workers: object) -> Any:
    s = Settings(
        REDIS_URL=env.redis_url,
        DATA_DIR=env.data_dir,
        API_KEYS=f"station-a:{hash_key(KEY_A)},station-b:{hash_key(KEY_B)}",
        REQUIRE_API_KEYS=True,
        MAX_ACTIVE_JOBS_PER_CLIENT=2,
        RETRY_AFTER_S=7,
    )
    with TestClient(create_app(s)) as c:
        yield c


# -- authentication -----------------------------------------------------------
def test_keyring_parses_and_identifies() -> None:
    ring = KeyRing.parse(f"a:{hash_key('k1')}\n# comment\nb:{hash_key('k2').upper()}")
    assert ring.identify("k1") == "a" and ring.identify("k2") == "b"
    assert ring.identify("k3") is None and ring.identify(None) is None
    assert ring.identify("x" * 10_000) is None
    for bad in ("a:nothex", "a", f"a b:{hash_key('k')}", f"a:{hash_key('k')},a:{hash_key('j')}"):
        with pytest.raises(ValueError) as e:
            KeyRing.parse(bad)
        assert "k1" not in str(e.value)


def test_required_keys_refuse_to_start_without_keys(env: Env) -> None:
    with pytest.raises(RuntimeError, match="REQUIRE_API_KEYS"):
        create_app(Settings(REDIS_URL=env.redis_url, DATA_DIR=env.data_dir, REQUIRE_API_KEYS=True))


def test_open_mode_says_so(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="service.auth"):
        load_ring(None, None, require=False)
    assert "OPEN" in caplog.text


def test_keys_are_required_and_never_logged(
    keyed: TestClient, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.DEBUG):
        r = keyed.get("/v1/clouds")
        assert_problem(r, 401)
        assert r.headers["www-authenticate"] == "ApiKey"
        assert_problem(keyed.get("/v1/clouds", headers={"X-API-Key": "wrong"}), 401)
        assert_problem(_post(keyed, b"ply\n"), 401)
        assert keyed.get("/v1/clouds", headers={"X-API-Key": KEY_A}).status_code == 200
        # probes, the scraper and the docs stay open
        for path in ("/healthz", "/readyz", "/metrics", "/openapi.json"):
            assert keyed.get(path).status_code == 200, path
    assert KEY_A not in caplog.text and "wrong" not in caplog.text


def test_viewer_page_opens_without_a_key_but_reveals_nothing(keyed: TestClient) -> None:
    # a browser cannot send X-API-Key when it opens a page: the page is served,
    # its data requests need the key (from #key=), and an unknown id is not told apart
    missing = keyed.get("/v1/clouds/cld_00000000000000000000000000/view")
    assert missing.status_code == 200
    assert "cld_00000000000000000000000000" in missing.text
    assert_problem(keyed.get("/v1/clouds/cld_00000000000000000000000000"), 401)
    # with the key the page looks the cloud up, as in open mode
    r = keyed.get("/v1/clouds/cld_00000000000000000000000000/view", headers={"X-API-Key": KEY_A})
    assert_problem(r, 404)
    # only the page itself: the data behind it stays closed
    assert_problem(keyed.get("/v1/clouds/cld_00000000000000000000000000/view/x"), 401)


def test_the_settings_repr_hides_the_keys() -> None:
    s = Settings(API_KEYS=f"a:{hash_key(KEY_A)}")
    assert hash_key(KEY_A) not in repr(s)


# -- admission ----------------------------------------------------------------
def test_per_client_bound_answers_429_with_retry_after(
    keyed: TestClient, rclient: TestClient, env: Env
) -> None:
    a = {"X-API-Key": KEY_A}
    # enough work that the first jobs are still active when the third arrives
    ids = []
    for seed in (201, 202):
        r = _post(keyed, ply_bytes(shapes.sphere(4000, seed=seed)), a)
        assert r.status_code == 202, r.text
        ids.append(r.json()["job_id"])
    r = _post(keyed, ply_bytes(shapes.sphere(500, seed=203)), a)
    body = assert_problem(r, 429)
    assert r.headers["retry-after"] == "7"
    assert body["limit_scope"] == "client" and body["limit"] == 2
    # another station is not held back by station-a's jobs
    r = _post(keyed, ply_bytes(shapes.sphere(500, seed=204)), {"X-API-Key": KEY_B})
    assert r.status_code == 202, r.text
    ids.append(r.json()["job_id"])
    for j in ids:
        assert wait_job(rclient, j, env=env, timeout=180, poll=0.2)[0]["status"] == "succeeded"
    # once they ended, station-a is admitted again
    r = _post(keyed, ply_bytes(shapes.sphere(500, seed=203)), a)
    assert r.status_code == 202, r.text
    wait_job(rclient, r.json()["job_id"], env=env, timeout=120, poll=0.2)


def test_global_bound(env: Env, workers: object) -> None:
    from jobs import keys
    from service.admission import Admission

    adm = Admission(
        env.redis,
        keys.QUEUE,
        max_active=0,
        max_active_per_client=0,
        retry_after_s=1,
        dedup=False,
        dedup_ttl_s=60,
    )
    # the session's workers may still be draining other tests' jobs: a job that
    # ends between r1 and r2 would free a slot, so start from an idle queue
    deadline = time.monotonic() + 180
    while adm.active() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert adm.active() == 0
    s = Settings(REDIS_URL=env.redis_url, DATA_DIR=env.data_dir, MAX_ACTIVE_JOBS=1)
    with TestClient(create_app(s)) as c:
        r1 = _post(c, ply_bytes(shapes.sphere(4000, seed=301)))
        assert r1.status_code == 202
        r2 = _post(c, ply_bytes(shapes.sphere(500, seed=302)))
        body = assert_problem(r2, 429)
        assert body["limit_scope"] == "global" and "retry-after" in r2.headers
        wait_job(c, r1.json()["job_id"], env=env, timeout=180, poll=0.2)


def test_declared_count_over_the_cap_is_422_while_streaming(rclient: TestClient) -> None:
    head = b"ply\nformat binary_little_endian 1.0\nelement vertex 5000000\n"
    head += b"property float x\nproperty float y\nproperty float z\nend_header\n"
    r = _post(rclient, head + b"\0" * 1200)
    body = assert_problem(r, 422)
    assert body["declared_points"] == 5_000_000


def test_stalled_body_is_cut_off_with_408() -> None:
    """The middleware alone, on a receive that stalls (TestClient sends bodies whole)."""
    import asyncio

    from service.admission import BodyTimeoutMiddleware
    from service.errors import RequestTimedOut

    async def app(scope: Any, receive: Any, send: Any) -> None:
        while (await receive()).get("more_body"):
            pass

    async def stalling() -> dict[str, Any]:
        await asyncio.sleep(5)
        return {"type": "http.request", "body": b"", "more_body": False}

    mw = BodyTimeoutMiddleware(app, idle_s=0.2, total_s=10)
    scope = {"type": "http", "method": "POST", "path": "/v1/clouds"}
    with pytest.raises(RequestTimedOut, match="stalled"):
        asyncio.run(mw(scope, stalling, None))


# -- deduplication and idempotency --------------------------------------------
def test_identical_upload_with_identical_params_is_deduplicated(
    rclient: TestClient, env: Env
) -> None:
    data = ply_bytes(shapes.sphere(700, seed=401))
    a, b = _post(rclient, data), _post(rclient, data)
    assert a.status_code == b.status_code == 202
    assert b.json()["job_id"] == a.json()["job_id"] and b.headers["deduplicated"] == "true"
    other = rclient.post(
        "/v1/clouds",
        files={"file": ("p.ply", data)},
        data={"params": json.dumps({**FAST, "n_scales": 9})},
    )
    assert other.json()["job_id"] != a.json()["job_id"], "other params: other work"
    for r in (a, other):
        wait_job(rclient, r.json()["job_id"], env=env, timeout=120)
    # after the cloud is deleted, the same upload is new work again
    assert rclient.delete(f"/v1/clouds/{a.json()['cloud_id']}").status_code == 204
    c = _post(rclient, data)
    assert c.status_code == 202 and c.json()["cloud_id"] != a.json()["cloud_id"]
    wait_job(rclient, c.json()["job_id"], env=env, timeout=120)


def test_idempotency_key_same_payload_same_job_other_payload_422(rclient: TestClient) -> None:
    d1 = ply_bytes(shapes.sphere(600, seed=501))
    d2 = ply_bytes(shapes.sphere(600, seed=502))
    h = {"Idempotency-Key": "rel-501"}
    a, b = _post(rclient, d1, h), _post(rclient, d1, h)
    assert a.json()["job_id"] == b.json()["job_id"]
    assert b.headers["idempotent-replayed"] == "true"
    body = assert_problem(_post(rclient, d2, h), 422)
    assert "idempotency" in body["type"]


# -- the work-horse sandbox ---------------------------------------------------
def test_memory_limit_turns_a_huge_allocation_into_memory_error() -> None:
    code = (
        "import numpy as np\n"
        "from worker.sandbox import limit_memory\n"
        "assert limit_memory(256)\n"
        "np.ones(1 << 20)\n"  # 8 MiB: fine
        "try:\n"
        "    np.ones(1 << 30)\n"  # 8 GiB: over the limit
        "except MemoryError:\n"
        "    print('MemoryError')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "MemoryError", out.stderr
