"""Small data records passed between subsystems.

Conventions (see DESIGN.md): poses are 4x4 float64 arrays, ``T_a_b`` maps points from frame b
into frame a; time is float64 seconds; point clouds are (N, 3) float64 arrays.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass(frozen=True, eq=False)
class LidarScan:
    """One lidar sweep in the sensor (``lidar``) frame.

    ``stamp`` is the scan time in seconds; ``times`` (optional, (N,)) are per-point times in
    seconds relative to ``stamp``. ``rings`` (optional, (N,) int) is the laser index of a
    spinning lidar when the data has one. ``source`` names the file or bag message it came from.
    """

    index: int
    stamp: float
    points: np.ndarray
    intensity: np.ndarray | None = None
    times: np.ndarray | None = None
    source: str = ""
    rings: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class ImuBatch:
    """IMU samples in the IMU frame: stamps (N,) s, gyro (N, 3) rad/s, accel (N, 3) m/s^2.

    ``accel`` is specific force (gravity included, about +9.81 on the up axis at rest).
    """

    stamps: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray

    def __len__(self) -> int:
        return int(self.stamps.shape[0])

    def shifted(self, offset_s: float) -> ImuBatch:
        """The same samples with ``offset_s`` subtracted from every stamp (another clock)."""
        return ImuBatch(self.stamps - offset_s, self.gyro, self.accel)


@dataclass(frozen=True, eq=False)
class GpsFixes:
    """GPS positions (N, 3) m of the antenna in a local Cartesian frame with z up (``world``)
    at ``stamps`` (N,) s, increasing."""

    stamps: np.ndarray
    positions: np.ndarray

    def __len__(self) -> int:
        return int(self.stamps.shape[0])


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One image of camera ``cam_id`` (``cam0``, ``cam1``) at ``stamp`` seconds.

    The image is read lazily through ``load`` so that a stream of frames stays cheap.
    """

    stamp: float
    cam_id: str
    path: Path | None
    load: Callable[[], np.ndarray] = field(repr=False)

    def image(self) -> np.ndarray:
        return self.load()


@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """Pinhole camera: intrinsics (fx, fy, cx, cy) px, distortion model and coefficients,
    resolution (width, height) px and the camera pose in the base frame, ``T_base_cam``."""

    intrinsics: tuple[float, float, float, float]
    distortion_model: str
    distortion: tuple[float, ...]
    resolution: tuple[int, int]
    T_base_cam: np.ndarray
    rate_hz: float | None = None


@dataclass(frozen=True)
class StereoCalibration:
    """Rectified pinhole pair: fx, fy, skew, cx, cy (px) and the baseline (m) along the left
    camera's x axis (the right camera sits at +baseline)."""

    fx: float
    fy: float
    skew: float
    cx: float
    cy: float
    baseline: float


@dataclass(frozen=True, eq=False)
class ImuNoise:
    """Continuous-time IMU noise densities from the sensor data sheet / calibration."""

    gyro_noise_density: float  # rad/s/sqrt(Hz)
    gyro_random_walk: float  # rad/s^2/sqrt(Hz)
    accel_noise_density: float  # m/s^2/sqrt(Hz)
    accel_random_walk: float  # m/s^3/sqrt(Hz)
    rate_hz: float | None = None


#: A consumer-grade MEMS IMU's data sheet (about a BMI088 / ICM-20948 class part), for an IMU
#: nothing gives the noise of (a manifest without it, a bag): continuous-time densities.
MEMS_DATASHEET_NOISE = ImuNoise(gyro_noise_density=2.0e-4, gyro_random_walk=2.0e-5, accel_noise_density=2.0e-3,
                                accel_random_walk=3.0e-3)


@dataclass(frozen=True, eq=False)
class Calibration:
    """Sensor extrinsics and intrinsics that a data set provides; missing parts are None.

    ``T_base_lidar`` places the lidar in the base frame (the IMU frame when an IMU exists);
    ``gps_lever_arm`` the GPS antenna in the IMU frame (m), ``gps_sigma_m`` a fix's noise per axis.
    """

    T_base_lidar: np.ndarray | None = None
    T_base_imu: np.ndarray | None = None
    cameras: dict[str, CameraCalibration] = field(default_factory=dict)
    imu_noise: ImuNoise | None = None
    gps_lever_arm: np.ndarray | None = None
    gps_sigma_m: float | None = None
    source: str = ""


@dataclass(frozen=True, eq=False)
class Keyframe:
    """A lidar keyframe: the scan index, its stamp, its pose ``T_world_lidar`` and the
    downsampled (deskewed) scan in the lidar frame; ``points`` None where the keyframe's scan is
    kept apart (the SLAM core's keyframes: ``LidarSlam.keyframe_points``)."""

    id: int
    scan_index: int
    stamp: float
    T_world_lidar: np.ndarray
    points: np.ndarray | None
