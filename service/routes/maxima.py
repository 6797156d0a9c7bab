"""Maxima of the signature at one scale.

Each kind reads what the worker stored for it: ``one_ring`` is a provider here;
``persistent`` (persistence, refined positions, scale ranges, cuts) is answered
by ``routes/analysis.py`` from the diagrams ``worker/features.py`` stores.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query

from api_schemas.analysis import MaximaCut
from api_schemas.results import Maxima, MaximaKind, Maximum
from jobs.artifacts import Artifact
from jobs.store import ArtifactStore

from ..errors import NotImplementedYet, responses
from ..state import State
from ..views import ready_cloud
from .results import resolve_scale

router = APIRouter(prefix="/v1/clouds", tags=["results"])

#: (store, cloud_id, scale, limit) -> (point indices, persistence or None), best first
Provider = Callable[[ArtifactStore, str, int, int], tuple[np.ndarray, np.ndarray | None]]


def one_ring(
    store: ArtifactStore, cloud_id: str, scale: int, limit: int
) -> tuple[np.ndarray, np.ndarray | None]:
    """Precomputed by the worker (worker/features.py): a slice, no graph pass here."""
    offsets = store.open_array(cloud_id, Artifact.ONE_RING_OFFSETS)
    index = store.open_array(cloud_id, Artifact.ONE_RING_INDEX)
    start = int(offsets[scale])
    stop = min(int(offsets[scale + 1]), start + limit)
    return np.asarray(index[start:stop]), None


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
        from .analysis import persistent_maxima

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
    scale = resolve_scale(times, scale, t, default=len(times) // 2)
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
