"""rosbag1 and rosbag2 (mcap, sqlite3) written from real KITTI scans load and map like the folder."""

import json

import laspy
import numpy as np
import pytest

from slam_app.config import DatasetConfig, load_config
from slam_app.datasets import open_dataset
from slam_app.datasets.rosbag import pointcloud2_to_raw
from slam_app.errors import InputError
from slam_app.pipelines.lidar import run_mapping
from slam_app.session import RunDirectory
from slam_app.types import ImuBatch, LidarScan
from tests.helpers import run_cli, write_bag

N_SCANS = 12
STAMP0 = 1317357000.0


@pytest.fixture(scope="module")
def kitti_folder_slice(kitti_scans, tmp_path_factory):
    """The first N real scans as a folder, with epoch-like stamps like a bag has."""
    folder = tmp_path_factory.mktemp("slice")
    scans = []
    for i in range(N_SCANS):
        src = kitti_scans / "scans" / f"{i:06d}.laz"
        (folder / src.name).write_bytes(src.read_bytes())
        las = laspy.read(src)
        scans.append((STAMP0 + 0.1 * i, np.c_[las.x, las.y, las.z], None))
    (folder / "times.txt").write_text("".join(f"{s[0]!r}\n" for s in scans))
    return folder, scans


def _map(path, tmp_path, name, **dataset):
    config = load_config()
    config.dataset = DatasetConfig(**dataset)
    run = RunDirectory.create(tmp_path / name)
    run_mapping(open_dataset(path, config.dataset), config, run)
    from slam_app.session import load_run

    return load_run(run.path).trajectory


@pytest.mark.parametrize("kind", ["ros1", "mcap", "sqlite3"])
def test_bag_maps_like_the_folder(kind, kitti_folder_slice, tmp_path):
    folder, scans = kitti_folder_slice
    bag = write_bag(tmp_path / ("kitti.bag" if kind == "ros1" else f"kitti_{kind}"), kind, scans, imu_rate_hz=100)
    dataset = open_dataset(bag)
    assert dataset.name == "rosbag" and dataset.lidar_count() == N_SCANS and dataset.imu_topic == "/imu"
    items = list(dataset.stream())
    lidar = [i for i in items if isinstance(i, LidarScan)]
    imu = [i for i in items if isinstance(i, ImuBatch)]
    # header stamps, not receive time (receive is 5 ms later in the bag)
    np.testing.assert_allclose([s.stamp for s in lidar], [s[0] for s in scans], atol=1e-6)
    assert sum(len(b) for b in imu) >= 100
    np.testing.assert_allclose(lidar[3].points, scans[3][1], atol=1e-5)  # float32 in the bag
    from_bag = _map(bag, tmp_path, "bag")
    from_folder = _map(folder, tmp_path, "folder")
    # the bag's IMU has no calibration: the run says it went unused, and how to bind it
    frames = json.loads((tmp_path / "bag" / "metrics.json").read_text())["frames"]
    assert "no calibration" in frames["imu_unused"] and "manifest" in frames["imu_unused"]
    assert json.loads((tmp_path / "folder" / "metrics.json").read_text())["frames"]["imu_unused"] is None
    np.testing.assert_allclose(from_bag.stamps, from_folder.stamps, atol=1e-6)
    # the bag's points are float32: LOAM's features move by their rounding (2.1 mm once, of 36)
    np.testing.assert_allclose(from_bag.positions, from_folder.positions, atol=5e-3)
    assert np.linalg.norm(from_folder.positions[-1]) > 7.0  # it really moved (about 0.7 m / scan)


def test_bag_per_point_time_field_is_used_for_deskew(kitti_folder_slice, tmp_path):
    """Velodyne-style relative `time` field from the azimuth: the scan is deskewed, and the
    pose is reported at the header stamp."""
    _, scans = kitti_folder_slice
    timed = []
    for stamp, points, _ in scans:
        azimuth = np.arctan2(points[:, 1], points[:, 0])
        timed.append((stamp, points, ((np.pi - azimuth) / (2 * np.pi) * 0.1).astype(np.float32)))
    bag = write_bag(tmp_path / "timed.bag", "ros1", timed)
    first = next(open_dataset(bag).stream())
    assert first.times is not None and 0.0 <= first.times.min() and first.times.max() <= 0.1
    trajectory = _map(bag, tmp_path, "timed")
    from slam_app.session import load_run

    metrics = load_run(tmp_path / "timed").metrics
    assert metrics["frames"]["deskewed"] == N_SCANS
    np.testing.assert_allclose(trajectory.stamps, [s[0] for s in scans], atol=1e-6)


def test_bag_without_pointcloud_is_exit_2(kitti_folder_slice, tmp_path):
    _, scans = kitti_folder_slice
    bag = write_bag(tmp_path / "imu_only.bag", "ros1", scans[:3], lidar_topic=None, imu_rate_hz=50)
    result = run_cli("map", bag, "--out", tmp_path / "out")
    assert result.returncode == 2
    assert "no sensor_msgs/PointCloud2 topic" in result.stderr and "imu_only.bag" in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "out").exists()


def test_named_topic_must_exist(kitti_folder_slice, tmp_path):
    _, scans = kitti_folder_slice
    bag = write_bag(tmp_path / "k.bag", "ros1", scans[:2])
    with pytest.raises(InputError, match="'/points' not in bag"):
        open_dataset(bag, DatasetConfig(lidar_topic="/points"))


def test_pointcloud2_ring_time_and_intensity_fields(kitti_folder_slice, tmp_path):
    """An Ouster-like PointCloud2 (padded 32-byte points: float32 x y z intensity, uint32 ``t``
    nanoseconds, uint16 ``ring``) in an mcap bag: the scans carry the exact rings, times and
    intensities written."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    _, scans = kitti_folder_slice
    typestore = get_typestore(Stores.ROS2_HUMBLE)
    types = typestore.types
    layout = [("x", 0, 7, "<f4"), ("y", 4, 7, "<f4"), ("z", 8, 7, "<f4"), ("intensity", 16, 7, "<f4"),
              ("t", 20, 6, "<u4"), ("ring", 24, 4, "<u2")]
    dtype = np.dtype({"names": [f[0] for f in layout], "formats": [f[3] for f in layout],
                      "offsets": [f[1] for f in layout], "itemsize": 32})
    written, messages = [], []
    for i, (stamp, points, _) in enumerate(scans[:3]):
        n = len(points)
        table = np.zeros(n, dtype=dtype)
        table["x"], table["y"], table["z"] = points[:, 0], points[:, 1], points[:, 2]
        table["intensity"] = (np.arange(n) % 256).astype(np.float32) + i
        table["t"] = (np.arange(n) * (100_000_000 // n)).astype(np.uint32)
        table["ring"] = (np.arange(n) * 3 + i) % 64
        written.append(table)
        sec = int(stamp)
        header = types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((stamp - sec) * 1e9))), frame_id="os")
        fields = [types["sensor_msgs/msg/PointField"](name=name, offset=offset, datatype=kind, count=1)
                  for name, offset, kind, _ in layout]
        messages.append((stamp, types["sensor_msgs/msg/PointCloud2"](
            header=header, height=1, width=n, fields=fields, is_bigendian=False, point_step=32, row_step=32 * n,
            data=np.frombuffer(table.tobytes(), dtype=np.uint8), is_dense=True)))
    bag = tmp_path / "ouster_mcap"
    msgtype = "sensor_msgs/msg/PointCloud2"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection("/ouster/points", msgtype, typestore=typestore)
        for stamp, msg in messages:
            writer.write(connection, int(round(stamp * 1e9)), typestore.serialize_cdr(msg, msgtype))

    raw = pointcloud2_to_raw(messages[0][1], "msg #0")
    assert raw.time_field == "t" and raw.time_values.dtype == np.uint32
    np.testing.assert_array_equal(raw.time_values, written[0]["t"])
    assert raw.rings.dtype == np.int64
    np.testing.assert_array_equal(raw.rings, written[0]["ring"].astype(np.int64))

    lidar = [item for item in open_dataset(bag).stream() if isinstance(item, LidarScan)]
    assert len(lidar) == 3
    for scan, table, (stamp, _, _) in zip(lidar, written, scans):
        assert scan.stamp == pytest.approx(stamp, abs=1e-6)
        np.testing.assert_array_equal(scan.points, np.c_[table["x"], table["y"], table["z"]].astype(np.float64))
        np.testing.assert_array_equal(scan.intensity, table["intensity"].astype(np.float64))
        np.testing.assert_array_equal(scan.rings, table["ring"].astype(np.int64))
        np.testing.assert_array_equal(scan.times, table["t"].astype(np.float64) * 1e-9)
