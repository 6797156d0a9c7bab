"""A label for a cloud from its nearest labelled neighbours (``GET .../classify``).

Computes the vote (:func:`hks.embedding.knn_predict`) over one row of descriptor
distances of the cached library: microseconds, nothing to precompute."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from api_schemas.analysis import (
    Classification,
    Neighbor,
)
from hks.embedding import knn_predict

from ..errors import responses
from ..state import State
from ..views import library_row, library_view

router = APIRouter(prefix="/v1/clouds", tags=["analysis"])


def _first_label(labels: list[str] | None) -> str | None:
    return labels[0] if labels else None


@router.get(
    "/{cloud_id}/classify", response_model=Classification, responses=responses(404, 409, 422)
)
def classify(
    cloud_id: str,
    state: State,
    k: Annotated[int, Query(ge=1, le=100, description="Labelled neighbours that vote.")] = 5,
    scale_invariant: bool = False,
) -> Classification:
    """A label predicted from the nearest labelled clouds (each votes with its first label)."""
    snap = library_view(state)
    i = library_row(state, snap, cloud_id)
    d = snap.distances(scale_invariant, i)
    others = [j for j in range(len(snap.ids)) if j != i]
    labels = [_first_label(snap.labels.get(snap.ids[j])) for j in others]
    pred = knn_predict(d[others], labels, k=k)
    return Classification(
        cloud_id=cloud_id,
        label=pred.label,
        confidence=pred.confidence,
        votes=pred.votes,
        neighbors=[
            Neighbor(
                cloud_id=snap.ids[others[n]],
                name=snap.names[others[n]],
                label=labels[n],
                distance=float(d[others[n]]),
            )
            for n in pred.neighbors.tolist()
        ],
    )
