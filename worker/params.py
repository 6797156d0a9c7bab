"""Wire parameters -> core parameters (same field names by construction)."""

from __future__ import annotations

from typing import Any

from api_schemas.params import AnalysisParams
from hks.pipeline import AnalysisParams as CoreParams


def to_core(params: AnalysisParams | dict[str, Any]) -> CoreParams:
    p = params if isinstance(params, AnalysisParams) else AnalysisParams.model_validate(params)
    d = p.model_dump()
    if d["times"] is not None:
        d["times"] = tuple(d["times"])
    return CoreParams(**d)
