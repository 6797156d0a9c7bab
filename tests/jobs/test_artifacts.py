"""The worker/service contract (jobs/artifacts.py): the stored feature set reads back
through the core's versioned codec, the summary keeps its types, rows keep their
fields."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hks import AnalysisParams, analyze_points
from hks.feature_sets import FEATURE_SET_VERSION, features_of
from hks.shape_analysis import analyse_shape
from jobs.artifacts import (
    ANALYSIS_TASK,
    PERSISTENT_DTYPE,
    AnalysisSummary,
    Artifact,
    decode_feature_set,
    encode_feature_set,
    shape_analysis_arrays,
)
from synthetic import shapes


@pytest.fixture(scope="module")
def analysed():
    return analyze_points(shapes.cube(1500, seed=4), AnalysisParams(n_eigenpairs=40))


def test_feature_set_round_trip_through_the_versioned_codec(analysed) -> None:
    fs = features_of(analysed)
    back = decode_feature_set(encode_feature_set(fs))
    assert back is not None
    for f in dataclasses.fields(fs):
        np.testing.assert_array_equal(np.asarray(getattr(back, f.name)), getattr(fs, f.name))


def test_a_feature_set_of_another_version_reads_as_absent(analysed) -> None:
    import io

    arrays = features_of(analysed).as_arrays()
    arrays["version"] = np.asarray(FEATURE_SET_VERSION + 1)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    assert decode_feature_set(np.frombuffer(buf.getvalue(), dtype=np.uint8)) is None
    assert decode_feature_set(np.frombuffer(b"not an npz", dtype=np.uint8)) is None


def test_shape_analysis_arrays_and_summary(analysed) -> None:
    sa = analyse_shape(analysed)
    arrays = shape_analysis_arrays(sa)
    assert arrays[Artifact.PERSISTENT].dtype == PERSISTENT_DTYPE
    offsets = arrays[Artifact.PERSISTENT_OFFSETS]
    assert offsets.shape == (len(sa.persistent) + 1,) and offsets[-1] == len(
        arrays[Artifact.PERSISTENT]
    )
    first = arrays[Artifact.PERSISTENT][offsets[0] : offsets[1]]
    np.testing.assert_array_equal(first["point"], sa.persistent[0].point_index)
    assert np.isinf(first["persistence"][0])  # the global maximum never dies
    summary = AnalysisSummary.of_analysis(sa)
    stored = {"extra": {AnalysisSummary.KEY: summary.as_dict()}}
    assert AnalysisSummary.of(stored) == summary
    assert summary.segmentation is not None
    assert summary.segmentation.n_segments == len(arrays[Artifact.SEGMENTS])
    assert AnalysisSummary.of({"extra": {}}) is None  # analysed before it existed


def test_the_task_path_names_the_worker_function() -> None:
    from worker.tasks import check_task_path, run_analysis

    check_task_path()
    assert f"{run_analysis.__module__}.{run_analysis.__qualname__}" == ANALYSIS_TASK
