"""The client's contract with the server: every method of ``HKSClient`` against the
real app (real Redis, real workers) with a succeeded cloud, and every answer parsed
by the client's models (``api_schemas``, read tolerantly) exactly as sent.

For each JSON method the raw body is fetched too: the client's model must hold
every field of it, nulls included, with the same values (so a client model that
drifts from the server's, as ``Similarity.distance`` once did, fails here), and
must still parse it when every object in it gains a field a newer server adds.
"""

from __future__ import annotations

import copy
import inspect
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from pydantic import BaseModel
from service_testkit import ply_bytes

from api_schemas.jobs import FINAL_STAGE, JobStatus
from hks_client import HKSClient, wire
from hks_client import errors as E
from synthetic import shapes

#: analyses with a global descriptor and a feature set (n_eigenpairs >= 31)
DESCRIBED = {"n_eigenpairs": 40, "n_scales": 24}


#: the last answer the client received (an httpx response hook on its connection)
_LAST: list[httpx.Response] = []


def sent() -> Any:
    """The JSON body of the answer the client parsed last, exactly as sent."""
    return _LAST[-1].json()


@pytest.fixture(scope="module")
def hc(client) -> Iterator[HKSClient]:  # type: ignore[no-untyped-def]
    def keep(response: httpx.Response) -> None:
        response.read()
        _LAST[:] = [response]

    client.event_hooks["response"].append(keep)
    try:
        yield HKSClient(http=client)
    finally:
        client.event_hooks["response"].remove(keep)


@pytest.fixture(scope="module")
def clouds(hc: HKSClient) -> dict[str, str]:
    """Two succeeded clouds with descriptors and feature sets."""
    jobs = {
        "a": hc.upload(ply_bytes(shapes.cube(2500, seed=41)), filename="a.ply", params=DESCRIBED),
        "b": hc.upload(
            ply_bytes(shapes.cylinder(2500, seed=42)), filename="b.ply", params=DESCRIBED
        ),
    }
    out = {}
    for key, created in jobs.items():
        job = hc.wait(created.job_id, timeout=180, poll=0.05)
        assert job.status == JobStatus.SUCCEEDED
        out[key] = created.cloud_id
    return out


ADDED = "zz_added_later"


def _with_extras(model: Any, raw: Any) -> Any:
    """``raw`` with one more field in every object that is a model (not in maps such
    as ``votes``), as a newer server might send."""
    if isinstance(model, BaseModel) and isinstance(raw, dict):
        out = {k: _with_extras(getattr(model, k, None), v) for k, v in raw.items()}
        return {**out, ADDED: {"x": 1}}
    if isinstance(model, list | tuple) and isinstance(raw, list):
        return [_with_extras(m, r) for m, r in zip(model, raw, strict=False)]
    return raw


def _without_added(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _without_added(v) for k, v in value.items() if k != ADDED}
    if isinstance(value, list):
        return [_without_added(v) for v in value]
    return value


def assert_parsed_exactly(model: BaseModel, raw: Any) -> None:
    """``model`` (what the client returned) holds every field of ``raw`` (what the
    server sent), nulls included, and parses ``raw`` with added fields the same."""
    dumped = model.model_dump(mode="json")
    _same(raw, dumped, "$")
    again = type(model).model_validate(_with_extras(model, copy.deepcopy(raw)))
    assert _without_added(again.model_dump(mode="json")) == dumped


def _same(raw: Any, got: Any, where: str) -> None:
    if isinstance(raw, dict):
        assert isinstance(got, dict), where
        for k, v in raw.items():
            assert k in got, f"{where}.{k}: sent by the server, dropped by the client"
            _same(v, got[k], f"{where}.{k}")
    elif isinstance(raw, list):
        assert isinstance(got, list) and len(got) == len(raw), where
        for i, (a, b) in enumerate(zip(raw, got, strict=True)):
            _same(a, b, f"{where}[{i}]")
    elif isinstance(raw, float) and isinstance(got, float):
        assert got == raw or (np.isnan(got) and np.isnan(raw)), where
    else:
        assert got == raw, f"{where}: sent {raw!r}, parsed {got!r}"


#: client method -> what it was checked with; every public method is here
COVERED: dict[str, Callable[..., None]] = {}


def covers(*names: str) -> Callable[[Callable[..., None]], Callable[..., None]]:
    def mark(f: Callable[..., None]) -> Callable[..., None]:
        for n in names:
            COVERED[n] = f
        return f

    return mark


def test_every_public_client_method_is_in_the_contract() -> None:
    public = {
        n
        for n, f in inspect.getmembers(HKSClient, inspect.isfunction)
        if not n.startswith("_") and n not in ("close",)
    }
    assert public <= set(COVERED), f"not checked against the server: {public - set(COVERED)}"


@covers("health", "ready", "request")
def test_health_and_readiness(hc: HKSClient) -> None:
    assert_parsed_exactly(hc.health(), sent())
    assert_parsed_exactly(hc.ready(), sent())
    hc.request("GET", "/healthz")
    assert sent() == {"status": "ok"}


@covers("upload", "job", "wait", "cloud", "cancel", "delete_cloud")
def test_job_life_and_cloud_metadata_nulls_included(hc: HKSClient) -> None:
    created = hc.upload(
        ply_bytes(shapes.sphere(1200, seed=43)), filename="s.ply", params={"n_eigenpairs": 400}
    )
    assert_parsed_exactly(created, sent())
    # queued: the analysis fields of the cloud and the job's times are null
    cloud = hc.cloud(created.cloud_id)
    raw = sent()
    assert_parsed_exactly(cloud, raw)
    assert raw["eigenvalues"] is None and raw["bbox"] is None and raw["diagnostics"] is None
    job = hc.job(created.job_id)
    job_raw = sent()
    assert_parsed_exactly(job, job_raw)
    assert job_raw["error"] is None
    canceled = hc.cancel(created.job_id)
    assert_parsed_exactly(canceled, sent())
    assert canceled.status == JobStatus.CANCELED
    with pytest.raises(E.JobCanceled):
        hc.wait(created.job_id, timeout=30)
    hc.delete_cloud(created.cloud_id)
    with pytest.raises(E.NotFound):
        hc.cloud(created.cloud_id)


@covers("clouds", "iter_clouds")
def test_cloud_list(hc: HKSClient, clouds: dict[str, str]) -> None:
    page = hc.clouds(limit=1)
    assert_parsed_exactly(page, sent())
    last = hc.clouds(limit=500)
    assert last.next_cursor is None  # null on the last page, parsed as None
    assert {clouds["a"], clouds["b"]} <= {c.cloud_id for c in hc.iter_clouds(page_size=2)}


def test_a_succeeded_cloud_and_its_job(hc: HKSClient, clouds: dict[str, str]) -> None:
    cloud = hc.cloud(clouds["a"])
    assert_parsed_exactly(cloud, sent())
    assert cloud.status == JobStatus.SUCCEEDED and cloud.eigenvalues
    job = hc.job(cloud.job_id)
    assert job.stage == FINAL_STAGE and job.finished_at is not None


@covers("signature", "points")
def test_arrays(hc: HKSClient, clouds: dict[str, str]) -> None:
    meta = hc.cloud(clouds["a"])
    sig = hc.signature(clouds["a"], scales=[0, 3])
    assert meta.n_points and sig.shape == (meta.n_points, 2)
    xyz, idx = hc.points(clouds["a"])
    assert xyz.shape == (meta.n_points, 3) and idx.shape == (meta.n_points,)


@covers("maxima")
def test_maxima_both_kinds(hc: HKSClient, clouds: dict[str, str]) -> None:
    one = hc.maxima(clouds["a"], scale=3, limit=5)
    raw = sent()
    assert_parsed_exactly(one, raw)
    assert all(m["persistence"] is None for m in raw["maxima"])  # null for one-ring
    pers = hc.maxima(clouds["a"], kind="persistent", limit=50)
    raw = sent()
    assert_parsed_exactly(pers, raw)
    assert any(m["persistence"] is None for m in raw["maxima"])  # the global maximum: infinite


@covers("similar", "similarity")
def test_similar_and_similarity(hc: HKSClient, clouds: dict[str, str]) -> None:
    a, b = clouds["a"], clouds["b"]
    for mode in ("global", "partial"):
        near = hc.similar(a, limit=3, mode=mode)
        raw = sent()
        assert_parsed_exactly(near, raw)
        sim = hc.similarity(a, b, mode=mode)
        raw = sent()
        assert_parsed_exactly(sim, raw)
        # the server sends distance null when a side has no features: the drift that
        # made the old client raise on a valid answer
        nulled = {**raw, "distance": None}
        assert wire.Similarity.model_validate(nulled).distance is None


@covers("segments", "highlights")
def test_segments_and_highlights(hc: HKSClient, clouds: dict[str, str]) -> None:
    a = clouds["a"]
    seg = hc.segments(a)
    raw = sent()
    assert_parsed_exactly(seg, raw)
    assert any(s["persistence"] is None for s in raw["segments"])  # the global maximum's
    hl = hc.highlights(a, scale=5, quantile=0.95)
    raw = sent()
    assert_parsed_exactly(hl, raw)


@covers("labels", "set_labels", "classify", "embedding")
def test_labels_classify_embedding(hc: HKSClient, clouds: dict[str, str]) -> None:
    a, b = clouds["a"], clouds["b"]
    assert hc.set_labels(b, ["contract-b"]) == ["contract-b"] == hc.labels(b)
    got = hc.classify(a, k=50)
    assert_parsed_exactly(got, sent())
    assert got.label is not None and got.neighbors
    emb = hc.embedding(dim=2)
    assert_parsed_exactly(emb, sent())
    assert {a, b} <= {p.cloud_id for p in emb.points}
    hc.set_labels(b, [])


@covers("compare")
def test_compare(hc: HKSClient, clouds: dict[str, str]) -> None:
    a = clouds["a"]
    c = hc.compare(a, a, tolerance=0.05)
    raw = sent()
    assert_parsed_exactly(c, raw)
    assert raw["scan"] == raw["reference"] == a and len(raw["registration"]["pose"]) == 4
    assert c.rms < 0.05 and c.regions == []  # a cloud lies on itself


@covers("render_png")
def test_render(hc: HKSClient, clouds: dict[str, str]) -> None:
    png = hc.render_png(clouds["a"], scale=2, width=64, height=48)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


@covers("parts")
def test_parts_of_a_split_scan(hc: HKSClient, clouds: dict[str, str]) -> None:
    two = np.vstack(
        [shapes.cube(1500, seed=43), shapes.sphere(1000, seed=44) + np.array([6.0, 0, 0])]
    )
    created = hc.upload(
        ply_bytes(two), filename="two.ply", params={**DESCRIBED, "keep_parts": "separate"}
    )
    parts = hc.parts(created.cloud_id, timeout=180, poll=0.05)
    assert_parsed_exactly(parts[-1], sent())
    assert [p.part_of.index for p in parts if p.part_of] == [0, 1]
    assert [p.n_points for p in parts] == [1500, 1000]
    assert all(p.status == JobStatus.SUCCEEDED for p in parts)
    scan = hc.cloud(created.cloud_id)
    assert_parsed_exactly(scan, sent())
    assert scan.parts is not None and [p.cloud_id for p in scan.parts] == [
        p.cloud_id for p in parts
    ]
    # any other upload is its own one part
    assert [c.cloud_id for c in hc.parts(clouds["a"])] == [clouds["a"]]


def test_tolerant_models_do_not_weaken_the_servers() -> None:
    """The client ignores an unknown parameter in a reported cloud; the server's own
    model still refuses it in a request."""
    from pydantic import ValidationError

    from api_schemas.params import AnalysisParams

    assert (
        wire.ReportedParams.model_validate({"n_eigenpairs": 40, "new_knob": 1}).n_eigenpairs == 40
    )
    with pytest.raises(ValidationError):
        AnalysisParams.model_validate({"n_eigenpairs": 40, "new_knob": 1})
