"""Per-point times of a spinning sweep from azimuth (``lidar.sweep_times``), and none for scans
that do not go round."""

import numpy as np
import pytest

from slam_app.config import SweepTimesConfig
from slam_app.lidar.field_of_view import sees_all_around
from slam_app.lidar.sweep_times import sweep_point_times, with_sweep_times
from slam_app.types import LidarScan


def _spinning_scan(direction: int, start_deg: float, rings: int = 16, per_ring: int = 900) -> np.ndarray:
    """Ring after ring, each a full turn from ``start_deg`` (+1: counter-clockwise), 5-25 m."""
    turn = np.radians(start_deg) + direction * np.linspace(0.0, 2 * np.pi, per_ring, endpoint=False)
    rng = np.random.default_rng(1)
    rows = []
    for ring in range(rings):
        r = rng.uniform(5.0, 25.0, per_ring)
        rows.append(np.c_[r * np.cos(turn), r * np.sin(turn), r * np.tan(np.radians(-15.0 + 2.0 * ring))])
    return np.vstack(rows)


@pytest.mark.parametrize("direction,start_deg", [("ccw", 0.0), ("cw", 180.0), ("cw", -45.0)])
def test_times_follow_the_turn_from_its_start(direction, start_deg):
    points = _spinning_scan(1 if direction == "ccw" else -1, start_deg)
    config = SweepTimesConfig(enabled=True, direction=direction, start_azimuth_deg=start_deg, period_s=0.1,
                              stamp_fraction=0.5)
    times = sweep_point_times(points, config)
    expected = np.linspace(0.0, 0.1, 900, endpoint=False) - 0.05  # the stamp half way round
    np.testing.assert_allclose(times[:900], expected, atol=1e-9)
    np.testing.assert_allclose(times[900:1800], expected, atol=1e-9)  # every ring the same sweep
    scan = with_sweep_times(LidarScan(0, 1.0, points), config)
    np.testing.assert_array_equal(scan.times, times)


def test_scans_that_do_not_go_round_keep_their_times_or_get_none():
    points = _spinning_scan(1, 0.0)
    config = SweepTimesConfig(enabled=True)
    assert sees_all_around(points)
    azimuth = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    crop = points[np.abs(azimuth) < 35.0]  # a 70 deg field of view
    assert not sees_all_around(crop) and with_sweep_times(LidarScan(0, 1.0, crop), config).times is None
    order = np.random.default_rng(0).permutation(len(points))  # the file's order does not matter
    np.testing.assert_array_equal(with_sweep_times(LidarScan(0, 1.0, points[order]), config).times,
                                  with_sweep_times(LidarScan(0, 1.0, points), config).times[order])
    one_azimuth = np.repeat([[5.0, 0.0, 0.0]], 500, axis=0)
    assert not sees_all_around(one_azimuth) and with_sweep_times(LidarScan(0, 1.0, one_azimuth), config).times is None
    own = np.linspace(0.0, 0.1, len(points))
    assert with_sweep_times(LidarScan(0, 1.0, points, times=own), config).times is own  # a file's own times
    assert with_sweep_times(LidarScan(0, 1.0, points), SweepTimesConfig()).times is None  # off by default


def test_the_kitti_preset_deskews_kitti_00_closer_to_its_official_poses(shared_data, tmp_path):
    """kitti_hdl64_101 is KITTI 00 frames 0-100 without point times: with the kitti preset's
    sweep times the odometry is closer to the official poses: frames 17-60 here, 0.119 -> 0.090 m
    (bench/sweep_times.py, frames 17-100: 0.127 -> 0.096 m; the other turning direction is worse
    than no times at all)."""
    from slam_app.config import load_config
    from slam_app.datasets import open_dataset
    from slam_app.datasets.kitti_calib import load_ground_truth
    from slam_app.evaluation import ate
    from slam_app.lidar.kiss import KissOdometry
    from slam_app.trajectory import Trajectory

    official_file = tmp_path / "official_0-100.txt"
    lines = (shared_data / "kitti00_imu_gps_gt" / "KITTI_00_gt.txt").read_text().splitlines()[:61]
    official_file.write_text("\n".join(lines) + "\n")
    recording = shared_data / "kitti_hdl64_101"
    kitti = load_config(preset="kitti")
    plain = load_config(preset="kitti")
    plain.lidar.sweep_times.enabled = False
    scans = list(open_dataset(recording, kitti.dataset).stream(0, 61))
    stamps = np.array([scan.stamp for scan in scans])
    official, _ = load_ground_truth(official_file, stamps, recording / "calib.txt")
    tail = slice(17, None)  # the official poses before frame 17 are interpolated inside the IMU gap

    def error(config) -> float:
        odometry = KissOdometry(config.lidar)
        poses = np.array([odometry.register(with_sweep_times(scan, config.lidar.sweep_times)).T_world_lidar
                          for scan in scans])
        return ate(Trajectory(stamps[tail], poses[tail]), Trajectory(official.stamps[tail],
                                                                     official.poses[tail])).stats.rmse

    deskewed, undeskewed = error(kitti), error(plain)
    assert deskewed < 0.85 * undeskewed, (deskewed, undeskewed)
