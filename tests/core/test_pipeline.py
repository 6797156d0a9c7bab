"""The whole pipeline: files in, every input point accounted for."""

from __future__ import annotations

import numpy as np
import pytest

from hks import AnalysisParams, InvalidCloudError, analyze_file, analyze_points
from hks.io import write_ply
from hks.pipeline import STAGES
from synthetic import shapes


def test_analyze_file_maps_every_input_point(tmp_path):
    pts = shapes.sphere(3000, seed=21)
    # duplicates (exact and near) and a large scanner offset
    raw = np.vstack([pts, pts[:100], pts[100:150] + 1e-9]) + np.array([1e5, -2e5, 30.0])
    path = tmp_path / "part.ply"
    write_ply(path, raw, binary=True)
    stages: list[str] = []
    res = analyze_file(
        str(path), AnalysisParams(n_eigenpairs=20), progress=lambda s, f: stages.append(s)
    )
    assert res.cloud.format == "ply"
    assert res.cloud.points.shape[0] == 3000
    assert res.input_map is not None and res.input_map.shape == (3150,)
    # a kept point represents itself, a duplicate its twin
    assert np.array_equal(res.input_map[res.cloud.input_index], np.arange(3000))
    twin = res.cloud.points[res.input_map[3000:]] + res.cloud.offset
    assert np.abs(twin - raw[3000:]).max() < 1e-6
    assert stages == [s for s in STAGES if s in stages]
    assert stages[:3] == ["reading", "cleaning", "laplacian"]
    sig_per_input = res.signature[res.input_map]
    assert sig_per_input.shape == (3150, res.times.size)


def test_voxel_downsampling_keeps_a_signature_per_input_point():
    pts = shapes.sphere(6000, seed=22)
    res = analyze_points(pts, AnalysisParams(n_eigenpairs=20, voxel_size=0.06))
    assert res.cloud.points.shape[0] < 6000
    assert res.input_map.shape == (6000,)
    # each input point is represented by a nearby analysed point
    d = np.linalg.norm(res.cloud.points[res.input_map] + res.cloud.offset - pts, axis=1)
    assert d.max() < 0.06 * np.sqrt(3)


def test_bad_file_is_a_typed_error(tmp_path):
    path = tmp_path / "junk.ply"
    path.write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\n"
        b"property float x\nproperty float y\nproperty float z\nend_header\n"
    )
    with pytest.raises(InvalidCloudError):
        analyze_file(str(path))


def test_every_result_reports_the_sampling_criterion():
    sharp = analyze_points(shapes.cube(6000, seed=23), AnalysisParams(n_eigenpairs=20))
    smooth = analyze_points(shapes.sphere(6000, seed=24), AnalysisParams(n_eigenpairs=20))
    for res in (sharp, smooth):
        crit = res.diagnostics["sampling"]
        assert crit["eps_cover"] > 0
        assert res.diagnostics["spacing"] > 0
    assert sharp.diagnostics["sampling"]["verdict"] == "fails_at_sharp_features"
    assert any("eps < rho/16" in w for w in sharp.diagnostics["warnings"])
    assert smooth.diagnostics["sampling"]["verdict"] == "holds"
