"""The recording manifest: streams from separate files on one clock, validated with one-line
errors; the shipped KITTI 00 examples open on the real data and map (GPS-INS over the drive)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from slam_app.config import DatasetConfig
from slam_app.datasets import open_dataset
from slam_app.datasets.kitti_calib import load_ground_truth
from slam_app.datasets.manifest import ManifestDataset
from slam_app.errors import InputError
from tests.helpers import example_manifest, run_cli, write_manifest


def _streams(folder: Path, imu_start: float = 100.0, gps_start: float = 100.0) -> None:
    """A 20 s IMU table (gtsam's KITTI layout) and 1 Hz GPS fixes, each on its own clock."""
    t = imu_start + np.arange(0.0, 20.0, 0.01)
    rows = np.column_stack([t, np.full_like(t, 0.01), np.zeros((t.size, 2)), np.full(t.size, 9.81),
                            np.zeros((t.size, 3))])
    np.savetxt(folder / "imu.txt", rows, header="Time dt accelX accelY accelZ omegaX omegaY omegaZ", comments="")
    g = gps_start + np.arange(0.0, 20.0, 1.0)
    np.savetxt(folder / "gps.txt", np.column_stack([g, np.zeros((g.size, 3))]), delimiter=",", header="Time,X,Y,Z",
               comments="")


def _manifest(folder: Path, **changes) -> Path:
    data = {"slam_app_recording": 1,
            "imu": {"path": "imu.txt", "format": "gtsam_kitti", "clock_offset_s": 100.0,
                    "noise": {"gyro_noise_density": 1e-4, "gyro_random_walk": 1e-5, "accel_noise_density": 1e-3,
                              "accel_random_walk": 1e-4}},
            "gps": {"path": "gps.txt", "clock_offset_s": 100.0}}
    return write_manifest(folder, data, changes)


def test_streams_land_on_the_recordings_clock(tmp_path):
    _streams(tmp_path, imu_start=46534.0, gps_start=46534.5)
    dataset = open_dataset(_manifest(tmp_path, imu__clock_offset_s=46534.0, gps__clock_offset_s=46534.0))
    assert isinstance(dataset, ManifestDataset) and not dataset.has_lidar
    assert dataset.imu.stamps[0] == pytest.approx(0.0) and dataset.gps.stamps[0] == pytest.approx(0.5)
    assert dataset.calibration.imu_noise.gyro_noise_density == 1e-4
    assert dataset.calibration.imu_noise.rate_hz == pytest.approx(100.0)


def test_an_imu_topic_of_a_bag_lands_on_the_recordings_clock(tmp_path):
    """The IMU from a bag's sensor_msgs/Imu topic (header stamps, the stream's clock offset
    taken off), beside GPS from its table; a topic not in the bag is one line naming both."""
    from slam_app.types import ImuBatch
    from tests.helpers import write_bag

    _streams(tmp_path)
    t = 100.0 + np.arange(0.0, 20.0, 0.01)
    gyro = np.column_stack([np.sin(t), np.cos(t), 0.1 * t])
    accel = np.column_stack([np.zeros_like(t), 0.5 * np.ones_like(t), np.full_like(t, 9.81)])
    write_bag(tmp_path / "imu.bag", "ros1", [(100.0, np.zeros((1, 3)), None)], lidar_topic=None,
              imu=ImuBatch(t, gyro, accel))
    dataset = open_dataset(_manifest(tmp_path, imu__path="imu.bag", imu__format="rosbag", imu__topic="/imu"))
    np.testing.assert_allclose(dataset.imu.stamps, t - 100.0, atol=1e-9)
    np.testing.assert_allclose(dataset.imu.gyro, gyro)
    np.testing.assert_allclose(dataset.imu.accel, accel)
    with pytest.raises(InputError, match=r"'/imu0' not in bag; topics: /imu \(sensor_msgs/msg/Imu"):
        open_dataset(_manifest(tmp_path, imu__path="imu.bag", imu__format="rosbag", imu__topic="/imu0"))
    with pytest.raises(InputError, match="imu.topic is for format rosbag"):
        open_dataset(_manifest(tmp_path, imu__topic="/imu"))


@pytest.mark.parametrize(("changes", "message"), [
    ({"imu__rate": 100}, "imu.rate: unknown key"),
    ({"imu__path": "nope.txt"}, "imu.path:"),
    ({"imu__format": "xsens"}, "imu.format:"),
    ({"gps__clock_offset_s": 150.0}, "do not overlap on the recording's clock"),
    ({"T_imu_lidar": [[1, 0, 0, 0], [0, 2, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "not a rotation"),
    ({"T_imu_lidar": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, "4x4"),
    ({"imu": None}, "GPS fixes need an imu stream"),
    ({"lidar": {"path": "scans"}}, "T_imu_lidar: needed with both a lidar and an IMU stream"),
])
def test_bad_manifest_is_one_line_naming_the_file_and_key(tmp_path, changes, message):
    _streams(tmp_path)
    if "lidar" in changes:
        from tests.helpers import scan_room, write_pcd

        (tmp_path / "scans").mkdir()
        for i in range(3):
            points, _ = scan_room(beams=8, columns=180)
            write_pcd(tmp_path / "scans" / f"{i:06d}.pcd", [("x", "<f4", points[:, 0]), ("y", "<f4", points[:, 1]),
                                                             ("z", "<f4", points[:, 2])], "binary")
    path = _manifest(tmp_path, **changes)
    with pytest.raises(InputError, match=message) as caught:
        ManifestDataset(path, DatasetConfig())
    assert str(path) in str(caught.value) and "\n" not in str(caught.value)


def test_bad_manifest_through_the_cli_exits_2(tmp_path):
    _streams(tmp_path)
    result = run_cli("map", _manifest(tmp_path, gps__lever=1), "--out", tmp_path / "run")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert [line for line in result.stderr.splitlines() if line.startswith("error:")] == [
        f"error: {tmp_path / 'recording.yaml'}: gps.lever: unknown key"]
    assert not (tmp_path / "run").exists()


def test_too_few_fixes_through_the_cli_are_one_line_and_exit_2(tmp_path):
    _streams(tmp_path)
    lines = (tmp_path / "gps.txt").read_text().splitlines()
    (tmp_path / "gps.txt").write_text("\n".join(lines[:3]) + "\n")  # two fixes: nothing to align the IMU to
    result = run_cli("map", _manifest(tmp_path), "--out", tmp_path / "run")
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-2000:]
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "could not align the IMU to the GPS" in errors[0], errors
    assert (tmp_path / "run" / "INCOMPLETE").exists()


def test_a_parked_start_is_skipped_until_the_attitude_is_observable(tmp_path):
    """20 s parked, then a drive that turns: GPS-INS starts once the fixes make the attitude
    observable instead of refusing the recording."""
    from slam_app.graph.gps_ins import gps_ins
    from slam_app.sim.sensors import ImuModel, simulate_imu
    from slam_app.sim.world import RoadLoop
    from slam_app.types import GpsFixes, ImuBatch, ImuNoise

    road, model = RoadLoop(period_s=30.0), ImuModel()
    moving = simulate_imu(road, np.eye(3), 60.0, model, np.random.default_rng(0))
    parked_t = np.arange(0.0, 20.0, 1.0 / model.rate_hz)
    at_rest = np.column_stack([np.zeros((parked_t.size, 2)), np.full(parked_t.size, 9.81)])
    R0 = road.T_world_body(np.array([0.0]))[0, :3, :3]
    imu = ImuBatch(np.concatenate([parked_t, 20.0 + moving["stamps"]]),
                   np.concatenate([np.zeros((parked_t.size, 3)), moving["gyro"]]),
                   np.concatenate([at_rest @ R0, moving["accel"]]))
    stamps = np.arange(0.5, 79.0, 1.0)
    positions = np.where(stamps[:, None] < 20.0, road.position(np.zeros(1))[0],
                         road.position(np.maximum(stamps - 20.0, 0.0)))
    positions = positions + np.random.default_rng(1).normal(scale=0.3, size=positions.shape)
    noise = ImuNoise(model.gyro_noise_density, model.gyro_random_walk, model.accel_noise_density,
                     model.accel_random_walk, model.rate_hz)
    result = gps_ins(imu, GpsFixes(stamps, positions), noise)
    assert 5 <= result.first_fix <= 25, result.first_fix
    truth = road.position(result.stamps - 20.0)
    moving_states = result.stamps > 21.0
    error = np.linalg.norm(result.T_world_imu[moving_states, :3, 3] - truth[moving_states], axis=1)
    assert np.sqrt(np.mean(error**2)) < 0.3


def test_kitti00_lidar_manifest_binds_the_real_streams(shared_data, tmp_path):
    dataset = open_dataset(example_manifest("kitti00_lidar_imu_gps.yaml", shared_data, tmp_path))
    assert dataset.lidar_count() == 101 and len(dataset.gps) == 470
    scans = [item for item in dataset.stream(0, 3)]
    gt_times = np.loadtxt(shared_data / "kitti00_imu_gps_gt" / "KITTI_00_gt_times.txt")
    assert [scan.stamp for scan in scans] == pytest.approx(gt_times[:3])
    # the IMU resumes at frame 14 (the data README): 1.41 s on the recording's clock
    resumed = dataset.imu.stamps[1]
    assert 1.3 < resumed < 1.5 and gt_times[13] < resumed <= gt_times[14]
    # the manifest's ground truth in the lidar frame (T_pose_imu @ T_imu_lidar) is the official
    # poses moved the way the KITTI loaders move them (inv(Tr) @ P @ Tr): the same relative motion
    gt = shared_data / "kitti00_imu_gps_gt"
    official, _ = load_ground_truth(gt / "KITTI_00_gt.txt", gt_times, shared_data / "kitti_hdl64_101" / "calib.txt")
    ours = dataset.ground_truth
    for a, b in ((0, 100), (17, 60), (500, 4000)):
        np.testing.assert_allclose(np.linalg.inv(ours.poses[a]) @ ours.poses[b],
                                   np.linalg.inv(official.poses[a]) @ official.poses[b], atol=1e-5)
    assert dataset.ground_truth_frame == "lidar"


def test_kitti00_gps_ins_manifest_maps_the_whole_drive(shared_data, tmp_path):
    out = tmp_path / "run"
    result = run_cli("map", example_manifest("kitti00_gps_ins.yaml", shared_data, tmp_path), "--out", out)
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "complete" and metrics["pipeline"] == "gps_ins"
    assert metrics["gps_ins"]["states"] == 469 and metrics["gps_ins"]["gated_fixes"] <= 4
    assert metrics["bias_walk"]["factor"] > 1  # the data sheet's walks are inconsistent with the fixes
    assert metrics["evaluation"]["ate"]["rmse"] < 0.6  # GPS fixes alone: 0.537 m (bench/kitti00_fusion.py)
    enu = np.loadtxt(out / "trajectory_enu_tum.txt")
    local = np.loadtxt(out / "trajectory_tum.txt")
    assert enu.shape == local.shape == (469, 8)
    assert np.abs(local[0, 1:4]).max() < 1e-9 and np.abs(enu[0, 1:4]).max() > 1.0
    assert not (out / "INCOMPLETE").exists()
