"""Per-point results: cleaned points, their normals and the heat kernel signature."""

from __future__ import annotations

from collections.abc import Iterator
from enum import StrEnum
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Query
from fastapi.responses import FileResponse, StreamingResponse

from api_schemas.results import Normals, Points, Signature
from hks import scales
from hks.scales import ScaleDefault, ScaleError, nearest_scales
from jobs.artifacts import Artifact
from jobs.errors import ArtifactMissing

from ..errors import InvalidInput, ResultUnavailable, responses
from ..state import State
from ..streaming import json_object, json_rows, npy_columns, npy_header, npy_records
from ..views import ready_cloud

router = APIRouter(prefix="/v1/clouds", tags=["results"])

NPY = "application/x-npy"
POINT_RECORD = np.dtype([("xyz", "<f8", (3,)), ("input_index", "<i8")])


class Format(StrEnum):
    JSON = "json"
    NPY = "npy"


def _ints(raw: str, what: str) -> list[int]:
    try:
        return [int(x) for x in raw.split(",") if x.strip()]
    except ValueError:
        raise InvalidInput(f"{what} must be comma-separated integers.") from None


def _floats(raw: str, what: str) -> list[float]:
    try:
        vals = [float(x) for x in raw.split(",") if x.strip()]
    except ValueError:
        raise InvalidInput(f"{what} must be comma-separated numbers.") from None
    if not all(np.isfinite(v) and v > 0 for v in vals):
        raise InvalidInput(f"{what} must be positive.")
    return vals


def resolve_scale(
    times: np.ndarray, scale: int | None, t: float | None, *, default: ScaleDefault
) -> int:
    """:func:`hks.scales.resolve_scale` (the one stored scale a query asks for: ``?scale=``,
    the scale nearest ``?t=``, or the named default), its refusals as 422."""
    try:
        return scales.resolve_scale(times, scale=scale, t=t, default=default)
    except ScaleError as e:
        if e.data.get("reason") == "both":
            raise InvalidInput("Give ?scale= or ?t=, not both.", loc=["query", "scale"]) from None
        raise InvalidInput(f"{e.detail}.", loc=["query", "scale"]) from None


def select_scales(
    times: np.ndarray, scales: str | None, t: str | None, *, max_columns: int | None = None
) -> list[int]:
    """The columns a query selects: distinct, in the order given, at most ``max_columns``
    (each column is n values of output: repeating one would multiply the answer)."""
    if scales is not None and t is not None:
        raise InvalidInput("Give ?scales= or ?times=, not both.")
    what = "scales" if scales is not None else "times"
    raw = scales if scales is not None else t
    if raw is not None and max_columns is not None and raw.count(",") >= max_columns:
        raise InvalidInput(
            f"{what} selects more than {max_columns} columns (at most {max_columns}).",
            max_columns=max_columns,
        )
    if scales is not None:
        sel = _ints(scales, "scales")
        bad = [s for s in sel if not 0 <= s < len(times)]
        if bad:
            raise InvalidInput(
                f"scales {bad[:10]} out of range 0..{len(times) - 1}.", loc=["query", "scales"]
            )
    elif t is not None:
        sel = nearest_scales(times, _floats(t, "times"))
    else:
        sel = list(range(len(times)))
    if not sel:
        raise InvalidInput("The selection is empty.")
    if len(set(sel)) != len(sel):
        seen: set[int] = set()
        dups = sorted({c for c in sel if c in seen or seen.add(c)})  # type: ignore[func-returns-value]
        raise InvalidInput(
            f"{what} selects scale{'s' if len(dups) > 1 else ''} {dups[:10]} more than once"
            + (" (several times are nearest the same stored scale)" if what == "times" else "")
            + "; ask for each column once.",
            duplicate_scales=dups[:10],
        )
    if raw is not None and max_columns is not None and len(sel) > max_columns:
        raise InvalidInput(f"{what} selects {len(sel)} columns; at most {max_columns}.")
    return sel


@router.get(
    "/{cloud_id}/points",
    response_model=Points,
    responses={**responses(404, 409, 422), 200: {"content": {NPY: {}}}},
)
def get_points(cloud_id: str, state: State, format: Format = Format.JSON) -> StreamingResponse:
    """Cleaned points in the client's coordinates with their input rows.

    ``format=npy``: one structured array, fields ``xyz`` (3 x f8) and ``input_index`` (i8).
    """
    rec = ready_cloud(state, cloud_id)
    pts = state.store.open_array(cloud_id, Artifact.POINTS)
    idx = state.store.open_array(cloud_id, Artifact.INPUT_INDEX)
    offset = np.asarray(rec.summary["offset"] if rec.summary else [0.0, 0.0, 0.0])
    n = pts.shape[0]
    if format == Format.NPY:

        def slab(i: int, j: int) -> np.ndarray:
            out = np.empty(j - i, dtype=POINT_RECORD)
            out["xyz"] = pts[i:j] + offset
            out["input_index"] = idx[i:j]
            return out

        return StreamingResponse(npy_records(POINT_RECORD, n, slab), media_type=NPY)
    body = json_object(
        {"offset": offset.tolist()},
        [
            ("points", json_rows(n, lambda i, j: pts[i:j] + offset)),
            ("input_index", json_rows(n, lambda i, j: np.asarray(idx[i:j]))),
        ],
    )
    return StreamingResponse(body, media_type="application/json")


@router.get(
    "/{cloud_id}/normals",
    response_model=Normals,
    responses={**responses(404, 409), 200: {"content": {NPY: {}}}},
)
def get_normals(cloud_id: str, state: State, format: Format = Format.JSON) -> StreamingResponse:
    """Unit normals of the cleaned points (PCA of 12 neighbours, oriented outwards
    consistently), the rows of ``/points``: what the viewer shades with.

    ``format=npy``: a float32 array of shape (n, 3).  409 ``result-unavailable``
    for a cloud analysed before normals were stored.
    """
    ready_cloud(state, cloud_id)
    try:
        nrm = state.store.open_array(cloud_id, Artifact.NORMALS)
    except ArtifactMissing:
        raise ResultUnavailable(
            f"Cloud {cloud_id!r} has no normals: it was analysed before this server "
            "stored them (re-upload it)."
        ) from None
    n = nrm.shape[0]
    if format == Format.NPY:

        def rows() -> Iterator[bytes]:
            yield npy_header(nrm.dtype, nrm.shape, fortran_order=False)
            for i in range(0, n, 65536):
                yield np.ascontiguousarray(nrm[i : i + 65536]).tobytes()

        return StreamingResponse(rows(), media_type=NPY)
    body = json_object({}, [("normals", json_rows(n, lambda i, j: np.asarray(nrm[i:j])))])
    return StreamingResponse(body, media_type="application/json")


@router.get(
    "/{cloud_id}/signature",
    response_model=Signature,
    responses={**responses(404, 409, 422), 200: {"content": {NPY: {}}}},
)
def get_signature(
    cloud_id: str,
    state: State,
    scales: Annotated[
        str | None, Query(description="Comma-separated scale indices.", examples=["0,5"])
    ] = None,
    times: Annotated[
        str | None, Query(description="Comma-separated times; nearest stored scale each.")
    ] = None,
    format: Format = Format.JSON,
    points: Annotated[
        Literal["analysed", "input"],
        Query(
            description="Rows: the analysed (cleaned) points, or every row of the uploaded "
            "file, each taking the signature of the analysed point that represents it "
            "(a dropped duplicate or voxel-thinned point gets its nearest kept point's)."
        ),
    ] = "analysed",
) -> StreamingResponse | FileResponse:
    """HKS values of shape (n_points, n_times) at the selected scales (default: all).

    ``format=npy`` streams a float64 .npy of that shape (Fortran order).
    """
    ready_cloud(state, cloud_id)
    all_times = state.store.open_array(cloud_id, Artifact.TIMES)
    cols = select_scales(all_times, scales, times, max_columns=state.settings.MAX_SIGNATURE_COLUMNS)
    by_input = points == "input"
    if format == Format.NPY and scales is None and times is None and not by_input:
        return FileResponse(state.store.array_path(cloud_id, Artifact.SIGNATURE), media_type=NPY)
    sig = state.store.open_array(cloud_id, Artifact.SIGNATURE)
    rows = state.store.open_array(cloud_id, Artifact.INPUT_MAP) if by_input else None
    if format == Format.NPY:
        return StreamingResponse(npy_columns(sig, cols, rows), media_type=NPY)
    n_rows = sig.shape[0] if rows is None else rows.shape[0]

    def slab(i: int, j: int) -> np.ndarray:
        # a copy of rows i..j at the selected scales
        return sig[i:j, cols] if rows is None else sig[np.asarray(rows[i:j])][:, cols]

    head = {"times": [float(all_times[c]) for c in cols], "scales": cols}
    return StreamingResponse(
        json_object(head, [("values", json_rows(n_rows, slab))]),
        media_type="application/json",
    )
