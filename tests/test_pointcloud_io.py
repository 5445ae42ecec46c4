"""Scan file readers on a real KITTI scan written back in every supported format."""

from pathlib import Path

import laspy
import numpy as np
import pytest

from slam_app.datasets.pointcloud_io import read_cloud
from slam_app.errors import ScanError
from slam_app.mapping import write_cloud


@pytest.fixture(scope="module")
def real_points(kitti_scans: Path) -> np.ndarray:
    las = laspy.read(kitti_scans / "scans" / "000000.laz")
    return np.c_[las.x, las.y, las.z]


def _write_pcd(path: Path, fields: list[tuple[str, str, np.ndarray]], encoding: str) -> None:
    names = " ".join(f for f, _, _ in fields)
    sizes = " ".join(str(np.dtype(t).itemsize) for _, t, _ in fields)
    kinds = " ".join({"f": "F", "u": "U", "i": "I"}[np.dtype(t).kind] for _, t, _ in fields)
    n = len(fields[0][2])
    header = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {names}\nSIZE {sizes}\nTYPE {kinds}\n"
              f"COUNT {' '.join('1' for _ in fields)}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
              f"POINTS {n}\nDATA {encoding}\n")
    table = np.empty(n, dtype=[(f, t) for f, t, _ in fields])
    for f, _, v in fields:
        table[f] = v
    with open(path, "wb") as handle:
        handle.write(header.encode())
        if encoding == "binary":
            handle.write(table.tobytes())
        else:
            for row in table:
                handle.write((" ".join(repr(v.item()) for v in row) + "\n").encode())


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_pcd_with_extra_fields(tmp_path, real_points, encoding):
    pts = real_points[:5000].astype(np.float32)
    intensity = np.linspace(0, 1, len(pts)).astype(np.float32)
    ring = (np.arange(len(pts)) % 64).astype(np.uint16)
    t = np.linspace(0, 0.1, len(pts)).astype(np.float32)
    fields = [("x", "<f4", pts[:, 0]), ("y", "<f4", pts[:, 1]), ("z", "<f4", pts[:, 2]),
              ("intensity", "<f4", intensity), ("ring", "<u2", ring), ("time", "<f4", t)]
    path = tmp_path / f"scan_{encoding}.pcd"
    _write_pcd(path, fields, encoding)
    cloud = read_cloud(path)
    np.testing.assert_allclose(cloud.points, pts.astype(np.float64), atol=1e-6)
    np.testing.assert_allclose(cloud.intensity, intensity, atol=1e-6)
    assert cloud.time_field == "time"
    np.testing.assert_allclose(cloud.time_values, t, atol=1e-7)


def test_pcd_xyz_only_binary(tmp_path, real_points):
    pts = real_points[:1000]
    path = tmp_path / "xyz.pcd"
    _write_pcd(path, [("x", "<f8", pts[:, 0]), ("y", "<f8", pts[:, 1]), ("z", "<f8", pts[:, 2])], "binary")
    cloud = read_cloud(path)
    np.testing.assert_array_equal(cloud.points, pts)
    assert cloud.intensity is None and cloud.time_values is None


def test_real_livox_pcd(shared_data):
    cloud = read_cloud(shared_data / "livox_avia_hku_loop" / "scans" / "000000.pcd")
    assert cloud.points.shape == (3430, 3)
    assert 0 <= cloud.intensity.min() and cloud.intensity.max() <= 255


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".laz", ".las"])
def test_write_then_read_each_format(tmp_path, real_points, suffix):
    path = tmp_path / f"map{suffix}"
    write_cloud(path, real_points)
    back = read_cloud(path)
    tolerance = 1e-3 if suffix in (".las", ".laz") else 1e-9
    np.testing.assert_allclose(back.points, real_points, atol=tolerance)


def test_kitti_bin(tmp_path, real_points):
    data = np.c_[real_points, np.full(len(real_points), 0.5)].astype(np.float32)
    path = tmp_path / "000000.bin"
    data.tofile(path)
    cloud = read_cloud(path)
    np.testing.assert_allclose(cloud.points, data[:, :3], atol=1e-6)


def test_truncated_files_name_the_problem(tmp_path, real_points):
    data = np.c_[real_points, np.zeros(len(real_points))].astype(np.float32)
    (tmp_path / "a.bin").write_bytes(data.tobytes()[:-6])
    with pytest.raises(ScanError, match="truncated KITTI .bin"):
        read_cloud(tmp_path / "a.bin")
    pcd = tmp_path / "b.pcd"
    _write_pcd(pcd, [("x", "<f4", data[:, 0]), ("y", "<f4", data[:, 1]), ("z", "<f4", data[:, 2])], "binary")
    pcd.write_bytes(pcd.read_bytes()[:-100])
    with pytest.raises(ScanError, match="truncated PCD"):
        read_cloud(pcd)
    laz = tmp_path / "c.laz"
    write_cloud(laz, real_points)
    laz.write_bytes(laz.read_bytes()[: laz.stat().st_size // 2])
    with pytest.raises(ScanError, match="c.laz"):
        read_cloud(laz)
    (tmp_path / "d.pcd").write_bytes(b"\x00\x01garbage")
    with pytest.raises(ScanError, match="no DATA line"):
        read_cloud(tmp_path / "d.pcd")
