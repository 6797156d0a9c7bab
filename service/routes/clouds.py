"""Clouds: upload (-> job), list, metadata, delete."""

from __future__ import annotations

import hashlib
import json
import time
from typing import Annotated, Any

from fastapi import APIRouter, Header, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import ValidationError

from api_schemas.clouds import Cloud, CloudCreated, CloudList
from api_schemas.jobs import JobStatus
from api_schemas.params import AnalysisParams
from jobs import ids, keys, library
from jobs.errors import IdempotencyConflict
from jobs.records import CloudRecord, now_iso

from ..auth import client_id
from ..errors import IdempotencyInProgress, InvalidInput, responses
from ..limits import MAX_FIELD_DEPTH, check_json_depth, check_text, strip_control
from ..state import AppState, State
from ..upload import ENVELOPE_BYTES, ReceivedUpload, receive_upload
from ..views import cloud_view, get_cloud, scope_tenant, summary_view
from .labels import parse_labels

router = APIRouter(prefix="/v1/clouds", tags=["clouds"])

MAX_NAME = 200
#: a cursor is a cloud id (jobs.ids), or empty for the first page
CURSOR_PATTERN = r"^(cld_[0-9a-f]{22})?$"
MAX_IDEMPOTENCY_KEY = 255
#: an Idempotency-Key whose first request made no record in this long was orphaned
IDEMPOTENCY_ORPHAN_S = 10.0

_UPLOAD_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {
                            "type": "string",
                            "format": "binary",
                            "description": "PLY, PCD, XYZ, PTS, CSV, TXT or NPY point cloud.",
                        },
                        "name": {"type": "string", "maxLength": MAX_NAME},
                        "params": {
                            "type": "string",
                            "description": "AnalysisParams as a JSON object (see schemas).",
                        },
                        "labels": {
                            "type": "string",
                            "description": "The cloud's labels as a JSON list of strings.",
                        },
                    },
                }
            }
        },
    }
}


def _params(raw: str | None, max_points: int) -> AnalysisParams:
    if raw:
        check_json_depth(raw, MAX_FIELD_DEPTH, "params")
    try:
        p = AnalysisParams() if raw in (None, "") else AnalysisParams.model_validate_json(raw)
    except ValidationError as e:
        errors = [
            {"loc": ["params", *e_["loc"]], "msg": e_["msg"], "type": e_["type"]}
            for e_ in e.errors()
        ]
        first = errors[0]
        raise InvalidInput(
            f"{'.'.join(map(str, first['loc']))}: {first['msg']}", errors=errors
        ) from None
    # the server's cap on points applies whatever the client asked for
    return p.model_copy(update={"max_points": min(p.max_points or max_points, max_points)})


def _submit(
    state: AppState,
    up: ReceivedUpload,
    params: AnalysisParams,
    name: str | None,
    idem_key: str | None,
    client: str,
    tenant: str,
) -> tuple[CloudCreated, bool]:
    """Store and enqueue; or, for a repeated Idempotency-Key, the first request's answer.

    Idempotency-Keys are per client: the same key from two stations names two
    requests, so one cannot pre-claim another's (predictable) keys nor read its
    uploads from the replies."""
    cloud_id, job_id = ids.new_cloud_id(), ids.new_job_id()
    idem = None
    if idem_key is not None:
        scoped_key = f"POST /v1/clouds\n{client}\n{idem_key}"
        idem = keys.idempotency(hashlib.sha256(scoped_key.encode()).hexdigest())
        # the request's fingerprint: the same key with another file, name or
        # parameters is a client error, not a replay
        fingerprint = hashlib.sha256(
            json.dumps([up.sha256, name, params.model_dump(mode="json")]).encode()
        ).hexdigest()
        mine = json.dumps(
            {"cloud_id": cloud_id, "job_id": job_id, "fingerprint": fingerprint, "at": time.time()}
        )
        for _ in range(3):  # the first holder may vanish (failed, deleted) between our calls
            if state.redis.set(idem, mine, nx=True, ex=state.settings.IDEMPOTENCY_TTL_S):
                break
            raw = state.redis.get(idem)
            if raw is None:
                continue
            first = json.loads(raw)
            if first["fingerprint"] != fingerprint:
                raise IdempotencyConflict()
            job = state.records.get_job(first["job_id"])
            if job is None:
                # no record: the first request is between its two writes (milliseconds),
                # or its API process died there; then the key is an orphan, and ours
                if time.time() - float(first.get("at", 0)) < IDEMPOTENCY_ORPHAN_S:
                    raise IdempotencyInProgress()
                if state.redis.get(idem) == raw:
                    state.redis.delete(idem)
                continue
            up.discard()
            return CloudCreated(
                cloud_id=first["cloud_id"], job_id=first["job_id"], status=job.status
            ), True
        else:
            raise InvalidInput("Could not settle the Idempotency-Key; retry the request.")

    # the file's real size against the tenant's quota (a replay above adds nothing)
    try:
        state.admission.check_quota(tenant, up.size)
    except BaseException:
        if idem is not None:
            state.redis.delete(idem)
        raise
    cloud = CloudRecord(
        cloud_id=cloud_id,
        job_id=job_id,
        name=name,
        created_at=now_iso(),
        filename=up.filename,
        format=up.format,
        size_bytes=up.size,
        sha256=up.sha256,
        params=params.model_dump(mode="json"),
        idempotency_key=idem,
        tenant=tenant,
    )
    try:
        state.store.adopt_upload(cloud_id, up.path, up.format)
        state.queue.submit(cloud, up.format)
    except BaseException:
        state.store.delete(cloud_id)
        if idem is not None:
            state.redis.delete(idem)
        raise
    state.metrics.upload_bytes.inc(up.size)
    state.metrics.jobs_submitted.inc()
    return CloudCreated(cloud_id=cloud_id, job_id=job_id, status=JobStatus.QUEUED), False


def _precheck(state: AppState, tenant: str, declared_bytes: int) -> None:
    state.admission.check_redis_memory()
    # the declared length is the file plus a little multipart framing: an
    # upload that cannot fit is refused before it is sent
    state.admission.check_quota(tenant, max(0, declared_bytes - ENVELOPE_BYTES))


def _admitted(
    state: AppState,
    client: str,
    token: str,
    sha256: str,
    work: dict[str, Any],
    created: CloudCreated,
) -> None:
    state.admission.convert(client, token, created.job_id)
    state.admission.remember(client, sha256, work, created.cloud_id)


def _upload_name(fields: dict[str, str], filename: str | None) -> str | None:
    """The cloud's name: the ``name`` field (422 with control characters), else the
    file's base name with its control characters replaced (it was not typed as a name)."""
    name = fields.get("name")
    if name:
        check_text(name, "name")
    else:
        name = strip_control(filename) if filename else None
    if name is not None and len(name) > MAX_NAME:
        raise InvalidInput(f"name is longer than {MAX_NAME} characters.")
    return name


@router.post(
    "",
    status_code=202,
    response_model=CloudCreated,
    openapi_extra=_UPLOAD_BODY,
    responses=responses(401, 403, 408, 409, 413, 415, 422, 429, 503, 507),
    summary="Upload a point cloud and queue its analysis",
)
async def upload_cloud(
    request: Request,
    state: State,
    idempotency_key: Annotated[
        str | None, Header(alias="Idempotency-Key", max_length=MAX_IDEMPOTENCY_KEY)
    ] = None,
) -> JSONResponse:
    """Multipart ``file`` (+ ``name``, ``params`` as JSON, ``labels``).  The same
    Idempotency-Key with the same file answers the first request's ids instead of
    queueing again; without one, the same file, params, name and labels from the
    same client answer the existing cloud (``Deduplicated: true``)."""
    client = client_id(request.scope)
    assert state.caller is not None and state.caller.tenant is not None  # may_write()
    tenant = state.caller.tenant
    declared = request.headers.get("content-length", "")
    # a full Redis (503) or a tenant at its quota (507), before the body is read
    await run_in_threadpool(_precheck, state, tenant, int(declared) if declared.isdigit() else 0)
    # refused before a byte of the body is read (429 + Retry-After); the
    # reservation counts this upload against every bound until it is a job
    token = await run_in_threadpool(state.admission.reserve, client)
    converted = False
    try:
        up = await receive_upload(
            request,
            state.store.new_upload_path(),
            max_bytes=state.settings.MAX_UPLOAD_BYTES,
            sniff=request.app.state.sniff,
            max_rows=state.settings.MAX_POINTS,
        )
        try:
            params = _params(up.fields.get("params"), state.settings.MAX_POINTS)
            name = _upload_name(up.fields, up.filename)
            labels = parse_labels(up.fields.get("labels"))
            wire = params.model_dump(mode="json")
            # the same work: same file and params, and the same name and labels (a
            # re-upload under another name is a new cloud, not the old one renamed)
            work = {"params": wire, "name": name, "labels": labels or []}
            # with an Idempotency-Key the client says itself which requests are one
            dup = (
                None
                if idempotency_key is not None
                else await run_in_threadpool(
                    state.admission.find_duplicate, client, up.sha256, work
                )
            )
            if dup is not None:  # the same work is already queued, running or done
                up.discard()
                headers = {"Location": f"/v1/jobs/{dup[1]}", "Deduplicated": "true"}
                body = CloudCreated(cloud_id=dup[0], job_id=dup[1], status=JobStatus(dup[2]))
                return JSONResponse(body.model_dump(mode="json"), status_code=202, headers=headers)
            created, replayed = await run_in_threadpool(
                _submit, state, up, params, name, idempotency_key, client, tenant
            )
            if labels and not replayed:
                await run_in_threadpool(library.set_labels, state.redis, created.cloud_id, labels)
            if not replayed:
                await run_in_threadpool(_admitted, state, client, token, up.sha256, work, created)
                converted = True
        except BaseException:
            up.discard()
            raise
    finally:
        if not converted:  # refused, duplicate, replayed, failed or disconnected
            # synchronous (two ZREMs, sub-millisecond): an await here could itself be
            # cancelled when the client went away, and leak the reservation until it expires
            state.admission.release(client, token)
    headers = {"Location": f"/v1/jobs/{created.job_id}"}
    if replayed:
        headers["Idempotent-Replayed"] = "true"
    return JSONResponse(created.model_dump(mode="json"), status_code=202, headers=headers)


@router.get("", response_model=CloudList, responses=responses(422))
def list_clouds(
    state: State,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    cursor: Annotated[
        str | None,
        Query(
            pattern=CURSOR_PATTERN,
            description="A next_cursor of an earlier page; empty or absent: the first page.",
        ),
    ] = None,
) -> CloudList:
    """Newest first.  ``next_cursor`` is null on the last page (an empty ``cursor``:
    the first page)."""
    cursor = cursor or None
    if cursor is not None and not ids.is_valid(cursor, "cld"):
        raise InvalidInput("cursor is not one this server returned.")
    page, next_cursor = state.records.page(limit, cursor, scope_tenant(state.caller))
    rows = [summary_view(c, j) for c, j in state.records.get_many(page)]
    return CloudList(data=rows, next_cursor=next_cursor)


@router.get("/{cloud_id}", response_model=Cloud, responses=responses(404))
def get_cloud_metadata(cloud_id: str, state: State) -> Cloud:
    rec, job = get_cloud(state, cloud_id)
    return cloud_view(rec, job, library.get_labels(state.redis, cloud_id))


@router.delete("/{cloud_id}", status_code=204, responses=responses(404))
def delete_cloud(cloud_id: str, state: State) -> Response:
    """Cancels its job if still active, then removes its records and every stored file."""
    rec, job = get_cloud(state, cloud_id)
    if not job.terminal:
        state.queue.cancel(job)
    # records first: a worker finishing now is then refused and cleans up after itself
    state.records.delete(rec)
    state.store.delete(cloud_id)
    return Response(status_code=204)
