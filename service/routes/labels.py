"""Labels of a cloud: set with ``PATCH /v1/clouds/{id}`` or at upload, read back, used
by similar / embedding / classify (stored with the library, ``jobs/library.py``)."""

from __future__ import annotations

import json

from fastapi import APIRouter

from api_schemas.analysis import (
    MAX_LABEL_LENGTH,
    MAX_LABELS,
    CloudLabels,
    LabelsUpdate,
)
from jobs import library
from jobs.errors import CloudNotFound

from ..errors import InvalidInput, responses
from ..limits import MAX_FIELD_DEPTH, check_json_depth, check_text
from ..state import State
from ..views import (
    get_cloud,
)

router = APIRouter(prefix="/v1/clouds", tags=["analysis"])


def parse_labels(raw: str | None) -> list[str] | None:
    """The ``labels`` form field of an upload: a JSON list of strings (422 otherwise)."""
    if raw is None or raw == "":
        return None
    check_json_depth(raw, MAX_FIELD_DEPTH, "labels")  # json.loads would recurse
    try:
        value = json.loads(raw)
    except ValueError:
        raise InvalidInput("labels must be a JSON list of strings.") from None
    if not isinstance(value, list) or not all(isinstance(x, str) for x in value):
        raise InvalidInput("labels must be a JSON list of strings.")
    return clean_labels(value)


def clean_labels(labels: list[str]) -> list[str]:
    out: list[str] = []
    for lab in labels:
        s = lab.strip()
        if not s or len(s) > MAX_LABEL_LENGTH:
            raise InvalidInput(f"Each label must have 1 to {MAX_LABEL_LENGTH} characters.")
        check_text(s, "A label")
        if s not in out:
            out.append(s)
    if len(out) > MAX_LABELS:
        raise InvalidInput(f"At most {MAX_LABELS} labels.")
    return out


@router.patch("/{cloud_id}", response_model=CloudLabels, responses=responses(404, 422))
def patch_cloud(cloud_id: str, body: LabelsUpdate, state: State) -> CloudLabels:
    """Set a cloud's labels (replacing them; ``[]`` clears them) and/or pin it
    (a pinned cloud is never removed by retention).  Any job status."""
    rec, _ = get_cloud(state, cloud_id)
    if body.labels is None and body.pinned is None:
        raise InvalidInput("Give labels, pinned, or both.")
    if body.labels is not None:
        labels = clean_labels(body.labels)
        if not library.set_labels(state.redis, cloud_id, labels):
            raise CloudNotFound(cloud_id)
    else:
        labels = library.get_labels(state.redis, cloud_id)
    pinned = rec.pinned
    if body.pinned is not None:
        if not state.records.set_pinned(cloud_id, body.pinned):
            raise CloudNotFound(cloud_id)
        pinned = body.pinned
    return CloudLabels(cloud_id=cloud_id, labels=labels, pinned=pinned)


@router.get("/{cloud_id}/labels", response_model=CloudLabels, responses=responses(404))
def get_labels(cloud_id: str, state: State) -> CloudLabels:
    rec, _ = get_cloud(state, cloud_id)
    labels = library.get_labels(state.redis, cloud_id)
    return CloudLabels(cloud_id=cloud_id, labels=labels, pinned=rec.pinned)
