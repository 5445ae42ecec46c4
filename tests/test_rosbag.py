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
    # the bag's IMU has no calibration: the run says so (its 1.2 s are too short for the IMU
    # chain to estimate the rotation and start, so the trajectory is the lidar's alone)
    bag_metrics = json.loads((tmp_path / "bag" / "metrics.json").read_text())
    assert "no calibration" in bag_metrics["imu_noise"]["source"] and bag_metrics["graph"]["imu_factors"] == 0
    assert json.loads((tmp_path / "folder" / "metrics.json").read_text())["imu_noise"] is None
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


@pytest.mark.sim
def test_a_bag_with_an_uncalibrated_imu_maps_with_it(tmp_path):
    """The simulator's 12 s drive written to a bag with its IMU mounted 20 deg off the lidar's
    axes and stamped 20 ms late, and no calibration anywhere: the run says so, estimates the
    IMU's rotation to the lidar from the window's keyframes (the vertical from the rotations
    within 0.5 deg; the heading about it from the turn's acceleration, within 6 deg: 5 s of
    0.5 m/s^2 against the lidar's positions), leaves the clock alone (this drive turns at a
    constant rate: nothing fixes the offset) and maps with the IMU: deskewing and IMU factors,
    the ATE within 1.5x of the same drive mapped with its exact calibration."""
    from scipy.spatial.transform import Rotation

    from slam_app.evaluation import evaluate
    from slam_app.sim.sequence import SimConfig, cached_sequence
    from slam_app.trajectory import read_tum

    simulated = open_dataset(cached_sequence(SimConfig(duration_s=12.0)))
    R_imu_base = Rotation.from_rotvec(np.radians(20.0) * np.array([0.0, 0.6, 0.8])).as_matrix()
    imu = simulated.imu  # the base (= IMU) frame; the lidar sits 0.3 m ahead, 0.4 m up, no rotation
    mounted = ImuBatch(imu.stamps + 0.02, imu.gyro @ R_imu_base.T, imu.accel @ R_imu_base.T)
    scans = [(s.stamp, s.points[::2], s.times[::2]) for s in simulated.stream() if isinstance(s, LidarScan)]
    bag = write_bag(tmp_path / "sim.bag", "ros1", scans, imu=mounted)
    window = tmp_path / "window.yaml"
    window.write_text("graph:\n  with_imu:\n    gravity_window_s: 5.0\n")
    result = run_cli("map", bag, "--out", tmp_path / "imu", "--config", window)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "no calibration" in result.stderr
    metrics = json.loads((tmp_path / "imu" / "metrics.json").read_text())
    found = metrics["graph"]["imu"]["gyro_calibration"]
    assert not found["calibrated"] and metrics["graph"]["imu_factors"] >= 30, metrics["graph"]
    estimated = np.array(found["R_imu_lidar"])
    up = np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(np.clip((estimated @ up) @ (R_imu_base @ up), -1.0, 1.0))) < 0.5, found
    assert np.degrees(Rotation.from_matrix(estimated @ R_imu_base.T).magnitude()) < 6.0, found
    assert not found["clock_offset_applied"] and found["clock_offset_sigma_s"] > 0.005, found
    assert metrics["odometry"]["imu_deskewed"] > 0 and metrics["frames"]["imu_unused"] is None
    config = load_config(settings={"graph.with_imu.gravity_window_s": 5.0})
    calibrated = run_mapping(simulated, config, RunDirectory.create(tmp_path / "calibrated"))
    assert calibrated["graph"]["imu_factors"] >= 30
    from_bag = evaluate(read_tum(tmp_path / "imu" / "trajectory_tum.txt"), simulated.ground_truth)["ate"]["rmse"]
    assert from_bag <= 1.5 * calibrated["evaluation"]["ate"]["rmse"], (from_bag, calibrated["evaluation"]["ate"])


def test_a_bag_run_with_its_imu_resumes_like_the_uninterrupted_run(kitti_folder_slice, tmp_path):
    """Stopped after 8 of the 12 scans and resumed: the core's IMU samples already reach past
    the scans it took (they wait for the streamed IMU), the stream repeats some, and the run
    goes on to the uninterrupted run's trajectory."""
    from slam_app.session import load_run

    _, scans = kitti_folder_slice
    bag = write_bag(tmp_path / "kitti.bag", "ros1", scans, imu_rate_hz=100)
    config = load_config(settings={"run.checkpoint_interval_s": 0.0})

    def stop_after_8(count: int) -> None:
        if count == 8:
            raise KeyboardInterrupt

    run = RunDirectory.create(tmp_path / "stopped")
    with pytest.raises(KeyboardInterrupt):
        run_mapping(open_dataset(bag), config, run, on_scan=stop_after_8)
    metrics = run_mapping(open_dataset(bag), config, RunDirectory.reopen(run.path), resume=True)
    assert metrics["resumed"][-1]["checkpoint"] and metrics["frames"]["imu_samples_dropped"] == 0
    straight = RunDirectory.create(tmp_path / "straight")
    run_mapping(open_dataset(bag), config, straight)
    np.testing.assert_allclose(load_run(run.path).trajectory.poses, load_run(straight.path).trajectory.poses,
                               rtol=0, atol=1e-9)
