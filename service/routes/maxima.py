"""Maxima of the signature at one scale.

Each kind reads what the worker stored for it (``hks.shape_analysis`` computed it,
``jobs.artifacts`` names it): ``one_ring`` is a slice of the maxima of every
scale; ``persistent`` (persistence, refined positions, scale ranges, cuts) reads
the rows of the stored diagram nearest the asked scale.  The default scale is
the kind's (``hks.scales.DEFAULT_SCALE``: the middle for one-ring, large t for
persistent maxima).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query

from api_schemas.analysis import MaximaCut
from api_schemas.results import Maxima, MaximaKind, Maximum
from hks.persistence import largest_gap_count
from hks.refinement import SNAP_KINDS
from hks.scales import DEFAULT_SCALE, nearest_scales
from jobs.artifacts import Artifact
from jobs.records import CloudRecord
from jobs.store import ArtifactStore

from ..errors import NotImplementedYet, responses
from ..state import AppState, State
from ..views import cloud_offset, finite_or_none, open_artifact, ready_cloud
from .results import resolve_scale

router = APIRouter(prefix="/v1/clouds", tags=["results"])

#: (store, cloud_id, scale, limit) -> (point indices, persistence or None), best first
Provider = Callable[[ArtifactStore, str, int, int], tuple[np.ndarray, np.ndarray | None]]


def one_ring(
    store: ArtifactStore, cloud_id: str, scale: int, limit: int
) -> tuple[np.ndarray, np.ndarray | None]:
    """Precomputed by the worker (hks.shape_analysis): a slice, no graph pass here."""
    offsets = store.open_array(cloud_id, Artifact.ONE_RING_OFFSETS)
    index = store.open_array(cloud_id, Artifact.ONE_RING_INDEX)
    start = int(offsets[scale])
    stop = min(int(offsets[scale + 1]), start + limit)
    return np.asarray(index[start:stop]), None


def persistent_maxima(
    state: AppState,
    rec: CloudRecord,
    *,
    scale: int | None,
    t: float | None,
    limit: int,
    min_persistence: float | None,
    relative: bool,
    cut: MaximaCut,
) -> Maxima:
    """Rows of the stored diagram nearest the asked scale, cut, best first."""
    cid = rec.cloud_id
    store = state.store
    times = np.asarray(store.open_array(cid, Artifact.TIMES))
    cols = np.asarray(open_artifact(store, cid, Artifact.PERSISTENT_SCALES, "persistence diagrams"))
    offsets = store.open_array(cid, Artifact.PERSISTENT_OFFSETS)
    # default: large t, where the corners of a part stand out (hks.scales.DEFAULT_SCALE)
    target = resolve_scale(times, scale, t, default=DEFAULT_SCALE[MaximaKind.PERSISTENT.value])
    s = nearest_scales(times[cols], [float(times[target])])[0]
    rows = np.asarray(store.open_array(cid, Artifact.PERSISTENT)[offsets[s] : offsets[s + 1]])
    pers = rows["persistence"]
    if cut == MaximaCut.GAP:
        count = largest_gap_count(pers)
    elif min_persistence is not None:
        key = rows["relative"] if relative else pers
        count = int(np.count_nonzero(key >= min_persistence))
    else:
        count = rows.shape[0]
    rows = rows[: min(count, limit)]
    idx = rows["point"]
    offset = cloud_offset(rec)
    xyz = np.asarray(store.open_array(cid, Artifact.POINTS)[idx]) + offset
    inputs = np.asarray(store.open_array(cid, Artifact.INPUT_INDEX)[idx])
    out: list[Maximum] = []
    for k, r in enumerate(rows):
        refined = int(r["snap"]) >= 0
        t0, t1 = float(r["t_first"]), float(r["t_last"])
        out.append(
            Maximum(
                point_index=int(r["point"]),
                input_index=int(inputs[k]),
                xyz=tuple(xyz[k].tolist()),
                value=float(r["value"]),
                persistence=finite_or_none(float(r["persistence"])),
                relative_persistence=finite_or_none(float(r["relative"])),
                refined_xyz=tuple((r["position"] + offset).tolist()) if refined else None,
                refinement=SNAP_KINDS[int(r["snap"]) + 1],
                scale_range=(t0, t1) if math.isfinite(t0) and math.isfinite(t1) else None,
            )
        )
    col = int(cols[s])
    return Maxima(t=float(times[col]), scale=col, kind=MaximaKind.PERSISTENT, maxima=out)


PROVIDERS: dict[MaximaKind, Provider] = {MaximaKind.ONE_RING: one_ring}


@router.get("/{cloud_id}/maxima", response_model=Maxima, responses=responses(404, 409, 422, 501))
def get_maxima(
    cloud_id: str,
    state: State,
    scale: Annotated[int | None, Query(ge=0, description="Scale index (default: middle).")] = None,
    t: Annotated[float | None, Query(gt=0, description="Time; the nearest stored scale.")] = None,
    kind: MaximaKind = MaximaKind.ONE_RING,
    limit: Annotated[int, Query(ge=1, le=10000)] = 100,
    min_persistence: Annotated[
        float | None, Query(ge=0, description="kind=persistent: keep persistence >= this.")
    ] = None,
    relative: Annotated[
        bool, Query(description="Read min_persistence as a fraction of the value range.")
    ] = False,
    cut: Annotated[
        MaximaCut, Query(description="kind=persistent: gap keeps those above the largest gap.")
    ] = MaximaCut.THRESHOLD,
) -> Maxima:
    """Local maxima of the HKS at one scale, largest first, in the client's coordinates.

    ``kind=persistent``: maxima of the smoothed HKS by decreasing persistence, from
    the diagrams the worker stored (at the stored scale nearest the one asked; the
    default is large t), with refined positions and scale ranges.
    """
    rec = ready_cloud(state, cloud_id)
    if kind == MaximaKind.PERSISTENT:
        return persistent_maxima(
            state,
            rec,
            scale=scale,
            t=t,
            limit=limit,
            min_persistence=min_persistence,
            relative=relative,
            cut=cut,
        )
    provider = PROVIDERS.get(kind)
    if provider is None:
        raise NotImplementedYet(
            f"Maxima of kind {kind.value!r} are not available on this server yet."
        )
    times = state.store.open_array(cloud_id, Artifact.TIMES)
    scale = resolve_scale(times, scale, t, default=DEFAULT_SCALE[kind.value])
    idx, persistence = provider(state.store, cloud_id, scale, limit)
    sig = state.store.open_array(cloud_id, Artifact.SIGNATURE)
    values = sig[idx, scale]  # F-ordered: one column is contiguous, few pages touched
    xyz = np.asarray(state.store.open_array(cloud_id, Artifact.POINTS)[idx])
    xyz = xyz + np.asarray(rec.summary["offset"] if rec.summary else [0.0, 0.0, 0.0])
    inputs = np.asarray(state.store.open_array(cloud_id, Artifact.INPUT_INDEX)[idx])
    return Maxima(
        t=float(times[scale]),
        scale=scale,
        kind=kind,
        maxima=[
            Maximum(
                point_index=int(i),
                input_index=int(inputs[k]),
                xyz=tuple(xyz[k].tolist()),
                value=float(values[k]),
                persistence=None if persistence is None else float(persistence[k]),
            )
            for k, i in enumerate(idx)
        ],
    )
