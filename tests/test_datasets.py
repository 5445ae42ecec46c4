"""Loaders on the real recordings of ../shared/data."""

from pathlib import Path

import laspy
import numpy as np
import pytest

from slam_app.config import DatasetConfig
from slam_app.datasets import LOADERS, guess_loader, open_dataset
from slam_app.datasets.kitti_calib import read_kitti_calib
from slam_app.trajectory import read_kitti_poses
from slam_app.types import CameraFrame, ImuBatch, LidarScan


def test_kitti_folder_ground_truth_is_moved_to_lidar_frame(kitti_scans):
    dataset = open_dataset(kitti_scans)
    assert dataset.name == "scans" and dataset.lidar_count() == 101
    Tr = read_kitti_calib(kitti_scans / "calib.txt")["Tr"]
    P = read_kitti_poses(kitti_scans / "poses.txt")
    np.testing.assert_allclose(dataset.ground_truth.poses[57], np.linalg.inv(Tr) @ P[57] @ Tr, atol=1e-12)
    np.testing.assert_allclose(dataset.ground_truth.stamps, np.arange(101) * 0.1, atol=1e-12)
    # lidar frame: x forward, so the car drives along +x (82.8 m, slight left drift)
    end = dataset.ground_truth.poses[-1][:3, 3]
    assert 80 < end[0] < 84 and 0 < end[1] < 10 and abs(end[2]) < 2


def test_kitti_folder_scans_match_the_laz(kitti_scans):
    dataset = open_dataset(kitti_scans)
    scans = list(dataset.stream(start=10, max_frames=2))
    assert [s.index for s in scans] == [10, 11]
    las = laspy.read(kitti_scans / "scans" / "000010.laz")
    np.testing.assert_array_equal(scans[0].points, np.c_[las.x, las.y, las.z])
    assert scans[0].stamp == pytest.approx(1.0) and scans[0].times is None


def test_livox_folder_loads_with_stamps(shared_data):
    dataset = open_dataset(shared_data / "livox_avia_hku_loop",
                           DatasetConfig(gt_path=str(shared_data / "livox_avia_hku_loop" / "optimized_poses.txt")))
    assert dataset.lidar_count() == 314
    scans = list(dataset.stream(max_frames=3))
    assert all(isinstance(s, LidarScan) for s in scans)
    assert scans[0].stamp == pytest.approx(1577836980.0991046) and scans[1].stamp - scans[0].stamp > 7
    assert scans[0].intensity is not None and 3000 <= len(scans[0].points) <= 5400
    assert len(dataset.ground_truth) == 314


def test_euroc_micro(shared_data):
    dataset = open_dataset(shared_data / "euroc_v101_micro")
    assert dataset.name == "euroc" and not dataset.has_lidar
    items = list(dataset.stream())
    frames = [i for i in items if isinstance(i, CameraFrame)]
    imu = [i for i in items if isinstance(i, ImuBatch)]
    assert sum(f.cam_id == "cam0" for f in frames) == 40 and sum(f.cam_id == "cam1" for f in frames) == 40
    assert frames[0].image().shape == (480, 752)
    stamps = np.concatenate([b.stamps for b in imu])
    assert np.all(np.diff(stamps) > 0)
    assert np.median(np.diff(dataset.imu.stamps)) == pytest.approx(0.005, abs=1e-6)
    assert len(dataset.imu) == 29120
    # IMU up to the last frame, in time order with the frames
    assert stamps[-1] <= frames[-1].stamp + 1e-9
    calib = dataset.calibration
    assert calib.cameras["cam0"].intrinsics == (458.654, 457.296, 367.215, 248.375)
    baseline = np.linalg.norm(calib.cameras["cam1"].T_base_cam[:3, 3] - calib.cameras["cam0"].T_base_cam[:3, 3])
    assert baseline == pytest.approx(0.110, abs=2e-3)  # the VI-Sensor's 11 cm stereo baseline
    assert calib.imu_noise.gyro_noise_density == pytest.approx(1.6968e-04)
    np.testing.assert_array_equal(calib.T_base_imu, np.eye(4))
    gt = dataset.ground_truth
    assert len(gt) == 2895 and gt.stamps[0] == pytest.approx(1403715273.262143)
    np.testing.assert_allclose(gt.positions[0], [0.878895, 2.1834, 0.948427])


def test_kitti_odometry_layout(tmp_path, kitti_scans):
    """The KITTI odometry tree, built from 5 real scans: .bin, calib.txt, times.txt, poses/XX.txt."""
    seq = tmp_path / "sequences" / "04"
    (seq / "velodyne").mkdir(parents=True)
    (tmp_path / "poses").mkdir()
    for i in range(5):
        las = laspy.read(kitti_scans / "scans" / f"{i:06d}.laz")
        np.c_[las.x, las.y, las.z, np.zeros(len(las.x))].astype(np.float32).tofile(seq / "velodyne" / f"{i:06d}.bin")
    (seq / "calib.txt").write_text((kitti_scans / "calib.txt").read_text())
    (seq / "times.txt").write_text("".join(f"{0.1037 * i:.6e}\n" for i in range(5)))
    lines = (kitti_scans / "poses.txt").read_text().splitlines()[:5]
    (tmp_path / "poses" / "04.txt").write_text("\n".join(lines) + "\n")
    assert guess_loader(tmp_path) is LOADERS["kitti"]
    for path in (tmp_path, seq):
        dataset = open_dataset(path)
        assert dataset.sequence_id == "04" and dataset.lidar_count() == 5
        scans = list(dataset.stream())
        assert scans[3].stamp == pytest.approx(0.3111) and scans[3].intensity is not None
        reference = open_dataset(kitti_scans).ground_truth.poses[:5]
        np.testing.assert_allclose(dataset.ground_truth.poses, reference, atol=1e-12)


def test_unknown_path_is_a_clear_error(tmp_path):
    from slam_app.errors import InputError

    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(InputError, match="no loader recognises"):
        open_dataset(tmp_path)
    with pytest.raises(InputError, match="no such file"):
        open_dataset(tmp_path / "missing")
    with pytest.raises(InputError, match="unknown dataset loader"):
        open_dataset(tmp_path, DatasetConfig(name="velodyne"))


def test_folder_without_times_uses_nominal_period(tmp_path, kitti_scans, caplog):
    scans = tmp_path / "scans"
    scans.mkdir()
    for i in range(3):
        (scans / f"{i}.laz").write_bytes((kitti_scans / "scans" / f"{i:06d}.laz").read_bytes())
    dataset = open_dataset(tmp_path, DatasetConfig(nominal_period_s=0.05))
    assert [s.stamp for s in dataset.stream()] == pytest.approx([0.0, 0.05, 0.1])
    assert "no times.txt" in caplog.text
    assert Path(dataset.summary()["scan_dir"]) == scans
