"""Deskewing with the IMU (exact math): a sweep taken while turning at a constant rate about an
axis tilted out of the lidar's and moving at a constant velocity comes back to the stamp."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from slam_app.lidar.imu_deskew import imu_deskewed
from slam_app.types import ImuBatch, LidarScan

R_LIDAR_IMU = Rotation.from_euler("x", 90.0, degrees=True).as_matrix()


def _sweep(offset_s: float = 0.0):
    stamps = np.arange(0.0, 2.0, 0.01) + offset_s  # on the IMU's clock
    rate = np.array([0.1, -0.2, 1.0])  # rad/s, IMU frame
    imu = ImuBatch(stamps, np.tile(rate, (len(stamps), 1)), np.zeros((len(stamps), 3)))
    rng = np.random.default_rng(0)
    world = rng.normal(size=(200, 3)) * 10.0  # the points in the lidar frame at the stamp
    times = rng.uniform(-0.05, 0.05, 200)
    velocity = np.array([8.0, 0.5, 0.0])  # m/s, lidar frame
    axis = R_LIDAR_IMU @ rate
    measured = np.stack([Rotation.from_rotvec(axis * t).as_matrix().T @ (p - velocity * t)
                         for p, t in zip(world, times)])
    return imu, LidarScan(0, 1.0, measured, times=times), world, velocity


def test_each_point_comes_back_to_the_stamp():
    imu, scan, world, velocity = _sweep()
    out = imu_deskewed(scan, imu, R_LIDAR_IMU, velocity)
    assert out.scan.times is None
    # the points at the sweep's middle; carried to the stamp by the lidar's motion to there
    at_stamp = out.scan.points @ out.T_stamp_middle[:3, :3].T + out.T_stamp_middle[:3, 3]
    assert np.abs(at_stamp - world).max() < 1e-9
    middle = 0.5 * (scan.times.min() + scan.times.max())
    assert np.allclose(out.T_stamp_middle[:3, 3], velocity * middle)
    skewed = np.abs(scan.points - world).max()
    assert skewed > 0.3  # what there was to correct


def test_the_clock_offset_is_applied_and_an_uncovered_sweep_is_refused():
    """A changing rate on an IMU clock 30 ms ahead: with the offset the points come back to the
    stamp, without it they do not; a sweep the samples do not cover, or no times, get None."""
    from slam_app.imu.preintegration import integrate_rotation

    stamps = np.arange(0.0, 2.0, 0.005) + 0.03
    gyro = np.column_stack([0.3 * np.sin(7 * stamps), 0.2 * np.cos(5 * stamps), 1.0 + 2.0 * np.sin(11 * stamps)])
    imu = ImuBatch(stamps, gyro, np.zeros_like(gyro))
    rng = np.random.default_rng(2)
    world = rng.normal(size=(200, 3)) * 10.0
    times = rng.uniform(-0.05, 0.05, 200)
    R_stamp = integrate_rotation(imu, 0.5, 1.03)
    measured = np.stack([R_LIDAR_IMU @ (R_stamp.T @ integrate_rotation(imu, 0.5, 1.03 + t)).T @ R_LIDAR_IMU.T @ p
                         for p, t in zip(world, times)])
    scan = LidarScan(0, 1.0, measured, times=times)

    def error(offset: float) -> float:
        out = imu_deskewed(scan, imu, R_LIDAR_IMU, np.zeros(3), clock_offset_s=offset)
        at_stamp = out.scan.points @ out.T_stamp_middle[:3, :3].T + out.T_stamp_middle[:3, 3]
        return float(np.abs(at_stamp - world).max())

    assert error(0.03) < 1e-9
    assert error(0.0) > 1e-3 and error(-0.03) > 1e-3
    assert imu_deskewed(LidarScan(0, 5.0, measured, times=times), imu, R_LIDAR_IMU, np.zeros(3)) is None
    assert imu_deskewed(LidarScan(0, 1.0, measured), imu, R_LIDAR_IMU, np.zeros(3)) is None


def test_a_changing_rate_is_followed_sample_by_sample():
    """A gyro whose rate changes at every sample: each point's rotation is the gyro integrated
    (zero-order hold) from the stamp to its time, as ``integrate_rotation`` gives it."""
    from slam_app.imu.preintegration import integrate_rotation

    stamps = np.arange(0.0, 2.0, 0.005)
    gyro = np.column_stack([0.3 * np.sin(7 * stamps), 0.2 * np.cos(5 * stamps), 1.0 + 0.5 * np.sin(11 * stamps)])
    imu = ImuBatch(stamps, gyro, np.zeros_like(gyro))
    rng = np.random.default_rng(1)
    points = rng.normal(size=(300, 3)) * 10.0
    times = rng.uniform(-0.05, 0.05, 300)
    out = imu_deskewed(LidarScan(0, 1.0, points, times=times), imu, R_LIDAR_IMU, np.zeros(3))
    at_stamp = out.scan.points @ out.T_stamp_middle[:3, :3].T + out.T_stamp_middle[:3, 3]
    for p, t, q in zip(points, times, at_stamp):
        R_stamp_t = (integrate_rotation(imu, 0.9, 1.0).T @ integrate_rotation(imu, 0.9, 1.0 + t))
        assert np.allclose(q, R_LIDAR_IMU @ R_stamp_t @ R_LIDAR_IMU.T @ p, atol=1e-9)
