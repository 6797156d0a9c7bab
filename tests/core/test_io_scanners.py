"""Scanner formats: LAS and LAZ (laspy + lazrs) and E57 (pye57), on files the
tests write with those same libraries."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from hks.errors import InvalidCloudError
from hks.io import SUPPORTED_FORMATS, load_file, load_points, read_point_cloud, sniff_format

laspy = pytest.importorskip("laspy")
pye57 = pytest.importorskip("pye57")

SCALE = 1e-4  # LAS stores integers times a scale: the round trip is exact to it


@pytest.fixture
def pts() -> np.ndarray:
    rng = np.random.default_rng(7)
    return rng.normal(size=(500, 3)) * [3.0, 2.0, 1.0] + [4.5e5, 5.2e6, 310.0]


def _write_las(path: Path, points: np.ndarray, *, version: str = "1.4", fmt: int = 6) -> None:
    header = laspy.LasHeader(point_format=fmt, version=version)
    header.scales = np.array([SCALE] * 3)
    header.offsets = np.floor(points.min(axis=0))
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    las.intensity = np.arange(len(points), dtype=np.uint16)
    las.write(str(path))  # .laz: compressed by the lazrs backend


@pytest.mark.parametrize(
    ("suffix", "version", "fmt"),
    [("las", "1.2", 3), ("las", "1.4", 6), ("laz", "1.4", 6), ("laz", "1.2", 1)],
)
def test_las_and_laz_round_trip(tmp_path, pts, suffix, version, fmt):
    path = tmp_path / f"scan.{suffix}"
    _write_las(path, pts, version=version, fmt=fmt)
    head = path.read_bytes()[:4096]
    assert sniff_format(head, None) == suffix  # from the bytes alone
    assert sniff_format(head, "upload.bin") == suffix
    loaded = load_file(path)
    assert loaded.format == suffix and suffix in SUPPORTED_FORMATS
    np.testing.assert_allclose(loaded.points, pts, rtol=0, atol=SCALE / 2 + 1e-9)
    # a file object reads the same
    np.testing.assert_array_equal(load_points(io.BytesIO(path.read_bytes())), loaded.points)


def test_las_refusals(tmp_path, pts):
    path = tmp_path / "scan.las"
    _write_las(path, pts)
    with pytest.raises(InvalidCloudError, match="declares 500 points; the limit is 100"):
        load_points(path, max_points=100)
    cut = tmp_path / "cut.las"
    cut.write_bytes(path.read_bytes()[:-2000])
    with pytest.raises(InvalidCloudError, match=r"LAS|truncated"):
        load_points(cut)
    with pytest.raises(InvalidCloudError, match=r"named \.las but is not a LAS file"):
        sniff_format(b"1 2 3\n", "a.las")


def test_garbage_las_header_is_refused_from_the_header(tmp_path):
    rng = np.random.default_rng(0)
    garbage = b"LASF" + rng.bytes(400)
    with pytest.raises(InvalidCloudError, match="not a valid LAS header"):
        sniff_format(garbage, "scan.las")
    path = tmp_path / "g.las"
    path.write_bytes(garbage)
    with pytest.raises(InvalidCloudError, match="not a valid LAS header"):
        load_points(path, format="las")  # before laspy, which would loop over the VLR count
    with pytest.raises(InvalidCloudError, match="truncated LAS header"):
        sniff_format(b"LASF" + b"\x00" * 50, None)


def _rotation_z(deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(quaternion w, x, y, z; rotation matrix) of a turn about z."""
    a = np.radians(deg)
    q = np.array([np.cos(a / 2), 0.0, 0.0, np.sin(a / 2)])
    r = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return q, r


def _write_e57(path: Path, scans: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> None:
    e57 = pye57.E57(str(path), mode="w")
    for local, quat, t in scans:
        data = {f"cartesian{c}": np.ascontiguousarray(local[:, j]) for j, c in enumerate("XYZ")}
        e57.write_scan_raw(data, rotation=quat, translation=t)
    e57.close()


def test_e57_scans_are_merged_each_with_its_pose(tmp_path):
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(300, 3)), rng.normal(size=(200, 3)) + np.array([5.0, 0.0, 0.0])
    qa, ra = _rotation_z(0)
    qb, rb = _rotation_z(90)
    ta, tb = np.array([100.0, 200.0, 3.0]), np.array([-40.0, 12.5, 1.0])
    path = tmp_path / "site.e57"
    _write_e57(path, [(a, qa, ta), (b, qb, tb)])
    assert sniff_format(path.read_bytes()[:4096], None) == "e57"
    loaded = load_file(path)
    expected = np.concatenate([a @ ra.T + ta, b @ rb.T + tb])  # atol: pye57 writes float32
    assert loaded.format == "e57" and loaded.points.shape == (500, 3)
    np.testing.assert_allclose(loaded.points, expected, atol=1e-5)
    assert any("merged 2 E57 scans" in w for w in loaded.warnings)
    # from a stream (copied to a temporary file for libE57Format), and cleaned
    np.testing.assert_allclose(load_points(io.BytesIO(path.read_bytes())), expected, atol=1e-5)
    cloud = read_point_cloud(path, min_points=10)
    assert cloud.format == "e57" and cloud.n_input == 500
    with pytest.raises(InvalidCloudError, match="declares 500 points; the limit is 400"):
        load_points(path, max_points=400)


def test_e57_corrupt_file_is_a_clear_error(tmp_path):
    path = tmp_path / "bad.e57"
    path.write_bytes(b"ASTM-E57" + b"\x00" * 2000)
    with pytest.raises(InvalidCloudError, match="E57"):
        load_points(path)


def test_service_sniffer_accepts_scanner_formats(tmp_path, pts):
    from service.formats import sniff

    path = tmp_path / "scan.laz"
    _write_las(path, pts)
    assert sniff(path.read_bytes()[:65536], "scan.laz") == "laz"
