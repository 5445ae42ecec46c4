"""KITTI raw-data IMU inputs as gtsam's examples ship them (``KittiEquivBiasedImu.txt`` and its
metadata) and the raw IMU -> velodyne -> camera calibration."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from slam_app.datasets.kitti_calib import read_kitti_calib
from slam_app.errors import InputError
from slam_app.types import ImuBatch, ImuNoise


def read_imu_table(path: str | Path, time_offset_s: float = 0.0) -> ImuBatch:
    """``Time dt accelX accelY accelZ omegaX omegaY omegaZ`` (header line, space separated;
    specific force m/s^2 and rad/s in the vehicle IMU frame, z up). Stamps become
    ``Time - time_offset_s`` so that they can share the camera clock."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "IMU file not found")
    try:
        table = np.loadtxt(path, skiprows=1, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise InputError(path, f"not a numeric table: {str(exc).splitlines()[0]}") from None
    if table.shape[0] == 0 or table.shape[1] != 8:
        raise InputError(path, "expected rows 'Time dt accelX accelY accelZ omegaX omegaY omegaZ'")
    if not np.isfinite(table).all():
        raise InputError(path, "non-finite IMU value")
    return ImuBatch(table[:, 0] - time_offset_s, table[:, 5:8].copy(), table[:, 2:5].copy())


def read_imu_noise(path: str | Path) -> ImuNoise:
    """gtsam's ``KittiEquivBiasedImu_metadata.txt`` (header + one row: body pose, accelerometer,
    gyroscope, integration, accel-bias and gyro-bias sigmas, average dt), read the way gtsam's
    IMUKittiExampleGPS uses them: the white-noise sigmas are continuous-time densities (it sets
    them as the accelerometer / gyroscope covariances), the bias sigmas are per IMU sample (its
    bias between-factor is ``sqrt(samples) * sigma``), so their density is ``sigma / sqrt(dt)``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "IMU metadata file not found")
    try:
        row = np.loadtxt(path, skiprows=1, dtype=np.float64).ravel()
    except ValueError as exc:
        raise InputError(path, f"not a numeric table: {str(exc).splitlines()[0]}") from None
    if row.size != 12:
        raise InputError(path, f"expected 12 values, got {row.size}")
    accel, gyro, _, accel_bias, gyro_bias, dt = row[6:12]
    if not dt > 0:
        raise InputError(path, f"AverageDeltaT must be > 0, got {dt}")
    per_sample_to_density = 1.0 / np.sqrt(dt)
    return ImuNoise(gyro_noise_density=float(gyro), gyro_random_walk=float(gyro_bias * per_sample_to_density),
                    accel_noise_density=float(accel), accel_random_walk=float(accel_bias * per_sample_to_density),
                    rate_hz=float(1.0 / dt))


def _raw_transform(values: dict[str, np.ndarray], name: str, path: Path) -> np.ndarray:
    try:
        T = np.eye(4)
        T[:3, :3] = values[f"{name}_R"].reshape(3, 3)
        T[:3, 3] = values[f"{name}_T"].reshape(3)
    except (KeyError, ValueError):
        raise InputError(path, f"missing or malformed {name}_R / {name}_T") from None
    return T


def T_camrect_imu(raw_calib_path: str | Path, odometry_calib_path: str | Path) -> np.ndarray:
    """IMU pose in the rectified cam0 frame of the odometry benchmark: ``Tr @ T_velo_imu``
    (``Tr`` = R_rect_00 @ velo_to_cam; raw file lines ``imu_to_velo_R: ...``, ``..._T: ...``)."""
    raw_calib_path, odometry_calib_path = Path(raw_calib_path), Path(odometry_calib_path)
    for path in (raw_calib_path, odometry_calib_path):
        if not path.is_file():
            raise InputError(path, "calibration file not found")
    values = read_kitti_calib(raw_calib_path)  # the same ``KEY: numbers`` lines
    T_velo_imu = _raw_transform(values, "imu_to_velo", raw_calib_path)
    calib = read_kitti_calib(odometry_calib_path)
    if "Tr" not in calib:
        raise InputError(odometry_calib_path, "no Tr (velodyne -> cam0) line")
    return calib["Tr"] @ T_velo_imu


def imu_clock_offset(raw_calib_path: str | Path) -> float:
    """The IMU / GPS clock minus the odometry sequence's time, from the calibration file's
    time-alignment line ``IMU/GPS Time = A + B + t_gt`` (A + B s)."""
    path = Path(raw_calib_path)
    if not path.is_file():
        raise InputError(path, "calibration file not found")
    match = re.search(r"Time\s*=\s*([0-9.]+)\s*\+\s*([0-9.]+)\s*\+\s*t", path.read_text())
    if match is None:
        raise InputError(path, "no 'Time = A + B + t' time-alignment line")
    return float(match.group(1)) + float(match.group(2))
