"""The worker/service contract (jobs/artifacts.py): the stored feature set reads back
through the core's versioned codec, the summary keeps its types, rows keep their
fields."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hks import AnalysisParams, analyze_points
from hks.feature_sets import FEATURE_SET_VERSION, features_of
from hks.part_index import INDEX_ENTRY_VERSION, IndexEntry, model_entry
from hks.shape_analysis import analyse_shape
from jobs.artifacts import (
    ANALYSIS_TASK,
    PERSISTENT_DTYPE,
    AnalysisSummary,
    Artifact,
    decode_feature_set,
    decode_part_index,
    decode_unavailable,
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


def _same_entry(a: IndexEntry, b: IndexEntry) -> None:
    assert a.diameter == b.diameter and a.sample_spacing == b.sample_spacing
    assert sorted(a.descriptors) == sorted(b.descriptors) and a.descriptors
    for k, d in a.descriptors.items():
        assert b.descriptors[k].dtype == d.dtype
        np.testing.assert_array_equal(b.descriptors[k], d)
    for name in ("keypoints", "sample"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(x, y)


def test_part_index_entry_round_trips_bit_for_bit_through_a_stored_npy(analysed, tmp_path) -> None:
    fs = features_of(analysed)
    entry = model_entry(fs, analysed.cloud.points)
    rec = entry.as_record()
    # a plain .npy, no pickle: what the store writes and memory-maps back
    np.save(tmp_path / "part_index.npy", rec, allow_pickle=False)
    back = decode_part_index(np.load(tmp_path / "part_index.npy", mmap_mode="r"))
    assert back is not None
    _same_entry(entry, back)
    # deterministic: the same cloud gives the same bytes
    again = model_entry(fs, analysed.cloud.points).as_record()
    assert again.dtype == rec.dtype and again.tobytes() == rec.tobytes()


def test_a_part_index_entry_of_another_version_or_constants_reads_as_absent(analysed) -> None:
    rec = model_entry(features_of(analysed), analysed.cloud.points).as_record()
    other = rec.copy()
    other["version"] = INDEX_ENTRY_VERSION + 1
    assert decode_part_index(other) is None
    other = rec.copy()
    other["params"][0, 0] += 1  # made with another INDEX_KEYPOINTS
    assert decode_part_index(other) is None
    assert decode_part_index(np.zeros(3, dtype=np.uint8)) is None


def test_the_worker_stores_the_entry_or_says_why_it_has_none(analysed) -> None:
    from worker.tasks import _part_index

    sa = analyse_shape(analysed)
    points = np.ascontiguousarray(analysed.cloud.points, dtype=np.float64)
    arrays: dict[str, np.ndarray] = {Artifact.POINTS: points}
    assert _part_index(sa, arrays) is sa
    back = decode_part_index(arrays[Artifact.PART_INDEX])
    assert back is not None
    _same_entry(model_entry(features_of(analysed), points), back)

    # no feature set (a cloud too large for one): a derived result unavailable, with why
    without = dataclasses.replace(sa, feature_set=None, unavailable={"feature_set": "too large"})
    arrays = {Artifact.POINTS: points}
    got = _part_index(without, arrays)
    assert Artifact.PART_INDEX not in arrays
    assert "too large" in got.unavailable["part_index"]
    stored = shape_analysis_arrays(got)
    assert Artifact.PART_INDEX not in stored
    reasons = decode_unavailable(stored[Artifact.UNAVAILABLE])
    assert reasons[Artifact.PART_INDEX] == got.unavailable["part_index"]
    assert AnalysisSummary.of_analysis(got).unavailable["part_index"] == reasons["part_index"]
