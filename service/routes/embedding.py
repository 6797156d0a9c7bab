"""The library's clouds placed in 2-D or 3-D (``GET /v1/embedding``).

Computes (:func:`hks.embedding.embed`: classical MDS or Isomap of the descriptor
matrix) once per library version and method; the result is kept with the cached
snapshot, so repeated queries are lookups."""

from __future__ import annotations

import hashlib
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query

from api_schemas.analysis import (
    EmbeddedCloud,
    Embedding,
    EmbeddingMethod,
)
from hks.embedding import embed

from ..errors import responses
from ..heavy import LRU, heavy
from ..state import State
from ..views import library_view

root_router = APIRouter(prefix="/v1", tags=["analysis"])


#: embeddings per API process, keyed by what they are computed from: the rows'
#: ids (a cloud's descriptor never changes) and the parameters; so a label PATCH
#: or another tenant's upload does not drop them
_EMBEDDINGS: LRU[np.ndarray] = LRU(32)


@root_router.get("/embedding", response_model=Embedding, responses=responses(422, 503))
@heavy("embedding")
def get_embedding(
    state: State,
    dim: Annotated[int, Query(ge=2, le=3)] = 2,
    method: EmbeddingMethod = EmbeddingMethod.MDS,
    scale_invariant: bool = False,
    n_neighbors: Annotated[int, Query(ge=1, le=100, description="Isomap's kNN.")] = 5,
) -> Embedding:
    """The library's clouds placed in 2-D or 3-D from their global descriptors."""
    snap = library_view(state)
    rows = hashlib.sha256("\n".join(snap.ids).encode()).hexdigest()
    key = (rows, method.value, dim, scale_invariant, n_neighbors)
    coords = _EMBEDDINGS.get(key)
    if coords is None:
        X = snap.matrices[scale_invariant]
        coords = (
            embed(X, method=method.value, n_components=dim, n_neighbors=n_neighbors)
            if len(snap.ids)
            else np.zeros((0, dim))
        )
        _EMBEDDINGS.put(key, coords)
    return Embedding(
        method=method,
        dim=dim,
        scale_invariant=scale_invariant,
        points=[
            EmbeddedCloud(
                cloud_id=cid,
                name=snap.names[i],
                labels=snap.labels.get(cid, []),
                coords=[float(x) for x in coords[i]],
            )
            for i, cid in enumerate(snap.ids)
        ],
    )
