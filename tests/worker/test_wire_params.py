"""The wire's AnalysisParams stays the core's: same names, same defaults, valid mapping."""

from __future__ import annotations

import dataclasses

import pytest
from pydantic import ValidationError

from api_schemas.params import AnalysisParams
from hks.pipeline import AnalysisParams as CoreParams
from worker.params import to_core


def test_every_wire_field_is_a_core_field_with_the_same_default() -> None:
    core = {f.name: f.default for f in dataclasses.fields(CoreParams)}
    wire = AnalysisParams()
    for name in AnalysisParams.model_fields:
        assert name in core, f"{name} is not a parameter of hks.pipeline.AnalysisParams"
        assert getattr(wire, name) == core[name], name


def test_mapping_to_the_core() -> None:
    p = to_core({"n_eigenpairs": 12, "times": [0.1, 0.2], "method": "pcl"})
    assert p == dataclasses.replace(CoreParams(), n_eigenpairs=12, times=(0.1, 0.2), method="pcl")


@pytest.mark.parametrize(
    "bad",
    [
        {"n_eigenpairs": 1},
        {"n_scales": 0},
        {"times": []},
        {"times": [0.0]},
        {"times": [2.0, 1.0]},
        {"t": -1.0},
        {"kernel_radius": 0.5},
        {"method": "x"},
        {"t_rule": "absolute"},
        {"max_points": 5},
        {"surprise": True},
    ],
)
def test_bounds(bad) -> None:
    with pytest.raises(ValidationError):
        AnalysisParams.model_validate(bad)
