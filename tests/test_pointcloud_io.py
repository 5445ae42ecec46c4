"""Scan file readers on a real KITTI scan written back in every supported format."""

from pathlib import Path

import laspy
import numpy as np
import open3d as o3d
import pytest

from slam_app.datasets.pointcloud_io import raw_cloud_from_fields, read_cloud
from slam_app.errors import ScanError
from slam_app.mapping import write_cloud
from tests.helpers import write_pcd


@pytest.fixture(scope="module")
def real_points(kitti_scans: Path) -> np.ndarray:
    las = laspy.read(kitti_scans / "scans" / "000000.laz")
    return np.c_[las.x, las.y, las.z]


PLY_TYPES = {"f4": "float", "f8": "double", "u1": "uchar", "u2": "ushort", "u4": "uint", "i1": "char",
             "i2": "short", "i4": "int"}


def write_ply(path: Path, fields: list[tuple[str, str, np.ndarray]], encoding: str) -> None:
    """A PLY with one vertex element; encoding: ascii, binary_little_endian, binary_big_endian."""
    order = ">" if encoding == "binary_big_endian" else "<"
    n = len(fields[0][2])
    table = np.empty(n, dtype=[(f, np.dtype(t).newbyteorder(order)) for f, t, _ in fields])
    for f, _, v in fields:
        table[f] = v
    header = f"ply\nformat {encoding} 1.0\ncomment slam_app test\nelement vertex {n}\n"
    header += "".join(f"property {PLY_TYPES[np.dtype(t).str[1:]]} {f}\n" for f, t, _ in fields) + "end_header\n"
    with open(path, "wb") as handle:
        handle.write(header.encode())
        if encoding == "ascii":
            for row in table:
                handle.write((" ".join(repr(v.item()) for v in row) + "\n").encode())
        else:
            handle.write(table.tobytes())


@pytest.fixture(scope="module")
def ouster_like(real_points) -> dict[str, np.ndarray]:
    """A real scan's points with Ouster-style fields: float32 intensity, uint32 nanosecond
    times ``t``, uint16 ``ring``."""
    n = 5000
    return {"x": real_points[:n, 0].astype(np.float32), "y": real_points[:n, 1].astype(np.float32),
            "z": real_points[:n, 2].astype(np.float32),
            "intensity": np.linspace(0, 255, n).astype(np.float32),
            "t": (np.arange(n) * 19_997).astype(np.uint32),  # 0 .. 0.1 s in ns
            "ring": ((np.arange(n) * 7) % 64).astype(np.uint16)}


def fields_of(columns: dict[str, np.ndarray]) -> list[tuple[str, str, np.ndarray]]:
    return [(name, values.dtype.str, values) for name, values in columns.items()]


def assert_ouster_columns(cloud, columns: dict[str, np.ndarray]) -> None:
    """The exact written values, with the documented dtypes."""
    expected_points = np.column_stack([columns[a].astype(np.float64) for a in "xyz"])
    assert cloud.points.dtype == np.float64 and cloud.points.shape == expected_points.shape
    np.testing.assert_array_equal(cloud.points, expected_points)
    assert cloud.intensity.dtype == np.float64
    np.testing.assert_array_equal(cloud.intensity, columns["intensity"].astype(np.float64))
    assert cloud.time_field == "t"
    assert cloud.time_values.dtype == np.dtype(np.uint32)  # native order, integers = nanoseconds
    np.testing.assert_array_equal(cloud.time_values, columns["t"])
    assert cloud.rings.dtype == np.int64
    np.testing.assert_array_equal(cloud.rings, columns["ring"].astype(np.int64))


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_pcd_with_extra_fields(tmp_path, real_points, encoding):
    pts = real_points[:5000].astype(np.float32)
    intensity = np.linspace(0, 1, len(pts)).astype(np.float32)
    ring = (np.arange(len(pts)) % 64).astype(np.uint16)
    t = np.linspace(0, 0.1, len(pts)).astype(np.float32)
    fields = [("x", "<f4", pts[:, 0]), ("y", "<f4", pts[:, 1]), ("z", "<f4", pts[:, 2]),
              ("intensity", "<f4", intensity), ("ring", "<u2", ring), ("time", "<f4", t)]
    path = tmp_path / f"scan_{encoding}.pcd"
    write_pcd(path, fields, encoding)
    cloud = read_cloud(path)
    np.testing.assert_allclose(cloud.points, pts.astype(np.float64), atol=1e-6)
    np.testing.assert_allclose(cloud.intensity, intensity, atol=1e-6)
    assert cloud.time_field == "time"
    np.testing.assert_allclose(cloud.time_values, t, atol=1e-7)


def test_pcd_xyz_only_binary(tmp_path, real_points):
    pts = real_points[:1000]
    path = tmp_path / "xyz.pcd"
    write_pcd(path, [("x", "<f8", pts[:, 0]), ("y", "<f8", pts[:, 1]), ("z", "<f8", pts[:, 2])], "binary")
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
    write_pcd(pcd, [("x", "<f4", data[:, 0]), ("y", "<f4", data[:, 1]), ("z", "<f4", data[:, 2])], "binary")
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


@pytest.mark.parametrize("writer", ["open3d", "literal_lzf"])
def test_binary_compressed_pcd_keeps_ring_time_and_intensity(tmp_path, ouster_like, writer):
    """binary_compressed PCD (open3d's LZF writer, and a hand-made one) with x y z intensity t ring."""
    path = tmp_path / f"{writer}.pcd"
    if writer == "open3d":
        cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.column_stack([ouster_like[a] for a in "xyz"])))
        for name in ("intensity", "t", "ring"):
            cloud.point[name] = o3d.core.Tensor(ouster_like[name].reshape(-1, 1))
        assert o3d.t.io.write_point_cloud(str(path), cloud, write_ascii=False, compressed=True)
    else:
        write_pcd(path, fields_of(ouster_like), "binary_compressed")
    assert b"DATA binary_compressed" in path.read_bytes()[:400]
    assert_ouster_columns(read_cloud(path), ouster_like)


@pytest.mark.parametrize("encoding", ["pcd ascii", "pcd binary", "pcd binary_compressed", "ply ascii",
                                      "ply binary_little_endian", "ply binary_big_endian"])
def test_one_cloud_gives_the_same_columns_in_every_encoding(tmp_path, ouster_like, encoding):
    """The same cloud as ascii / binary / binary_compressed PCD and ascii / binary PLY reads back
    as the exact written arrays (so every encoding gives identical RawCloud columns), the
    integer time field staying uint32 nanoseconds in the ascii files too."""
    suffix, data = encoding.split()
    path = tmp_path / f"cloud.{suffix}"
    (write_pcd if suffix == "pcd" else write_ply)(path, fields_of(ouster_like), data)
    assert_ouster_columns(read_cloud(path), ouster_like)


def test_field_names_match_exactly(tmp_path, ouster_like):
    """Only the names of the tables, spelled exactly, are picked (as every reader did before the
    one field table): ``Intensity`` and ``RING`` are not intensity and ring."""
    columns = {"x": ouster_like["x"], "y": ouster_like["y"], "z": ouster_like["z"],
               "Intensity": ouster_like["intensity"], "RING": ouster_like["ring"],
               "timestamp": ouster_like["t"].astype(np.float64) * 1e-9}
    path = tmp_path / "names.pcd"
    write_pcd(path, fields_of(columns), "binary")
    cloud = read_cloud(path)
    np.testing.assert_array_equal(cloud.points, np.column_stack([ouster_like[a] for a in "xyz"]).astype(np.float64))
    assert cloud.intensity is None and cloud.rings is None
    assert cloud.time_field == "timestamp"
    np.testing.assert_array_equal(cloud.time_values, columns["timestamp"])


def test_las_extra_dimensions_ring_and_time(tmp_path, real_points):
    """LAS / LAZ extra-bytes dimensions ``ring`` and ``t`` are picked; ``gps_time`` is not a
    time field (GPS week seconds or adjusted GPS time, another epoch than the scan stamps)."""
    n = 3000
    ring = (np.arange(n) % 32).astype(np.uint16)
    t = (np.arange(n) * 33_000).astype(np.uint32)
    intensity = (np.arange(n) % 4096).astype(np.uint16)
    for suffix, extra in ((".laz", True), (".las", False)):
        header = laspy.LasHeader(point_format=1, version="1.4")
        if extra:
            header.add_extra_dims([laspy.ExtraBytesParams("ring", np.uint16), laspy.ExtraBytesParams("t", np.uint32)])
        header.scales = np.array([0.001, 0.001, 0.001])
        header.offsets = np.floor(real_points[:n].min(axis=0))
        las = laspy.LasData(header)
        las.x, las.y, las.z = real_points[:n, 0], real_points[:n, 1], real_points[:n, 2]
        las.intensity = intensity
        las.gps_time = 3.5e8 + np.arange(n) * 1e-5
        if extra:
            las.ring, las.t = ring, t
        path = tmp_path / f"scan{suffix}"
        las.write(str(path))
        back = laspy.read(path)
        cloud = read_cloud(path)
        np.testing.assert_array_equal(cloud.points, np.c_[back.x, back.y, back.z])
        np.testing.assert_allclose(cloud.points, real_points[:n], atol=1e-3)
        np.testing.assert_array_equal(cloud.intensity, intensity.astype(np.float64))
        if extra:
            assert cloud.time_field == "t" and cloud.time_values.dtype == np.uint32
            np.testing.assert_array_equal(cloud.time_values, t)
            np.testing.assert_array_equal(cloud.rings, ring.astype(np.int64))
        else:
            assert cloud.time_values is None and cloud.time_field is None and cloud.rings is None


def test_missing_axis_and_ragged_columns_name_the_source(tmp_path, ouster_like):
    flat = [f for f in fields_of(ouster_like) if f[0] != "z"]
    write_pcd(tmp_path / "flat.pcd", flat, "binary_compressed")
    with pytest.raises(ScanError, match=r"flat\.pcd.*PCD has no 'z' field \(fields: x y intensity t ring\)"):
        read_cloud(tmp_path / "flat.pcd")
    write_ply(tmp_path / "flat.ply", flat, "binary_little_endian")
    with pytest.raises(ScanError, match=r"flat\.ply.*PLY vertex has no 'z' field \(fields: x y intensity t ring\)"):
        read_cloud(tmp_path / "flat.ply")
    columns = {a: ouster_like[a] for a in "xyz"}
    with pytest.raises(ScanError, match=r"scan #3.*'ring' has shape \(4999,\), expected \(5000,\)"):
        raw_cloud_from_fields({**columns, "ring": ouster_like["ring"][:-1]}, "scan #3")
    with pytest.raises(ScanError, match=r"scan #4.*'intensity' has shape \(5000, 2\)"):
        raw_cloud_from_fields({**columns, "intensity": np.zeros((5000, 2))}, "scan #4")
    cloud = raw_cloud_from_fields({**columns, "intensity": ouster_like["intensity"].reshape(-1, 1)}, "scan #5")
    np.testing.assert_array_equal(cloud.intensity, ouster_like["intensity"].astype(np.float64))


def test_truncated_binary_compressed_pcd_is_a_scan_error(tmp_path, ouster_like):
    path = tmp_path / "cut.pcd"
    write_pcd(path, fields_of(ouster_like), "binary_compressed")
    path.write_bytes(path.read_bytes()[:-500])
    with pytest.raises(ScanError, match=r"cut\.pcd.*binary_compressed.*truncated or corrupt"):
        read_cloud(path)
