"""Lidar odometry through KISS-ICP's Python API."""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.config.config import AdaptiveThresholdConfig, DataConfig, MappingConfig, RegistrationConfig
from kiss_icp.kiss_icp import KissICP

from slam_app.config import LidarConfig
from slam_app.errors import ScanError
from slam_app.lidar.preprocess import check_point_times
from slam_app.types import LidarScan

MIN_POINTS_IN_RANGE = 20


def kiss_config(config: LidarConfig) -> KISSConfig:
    """Our lidar settings as a KISS-ICP config."""
    return KISSConfig(
        data=DataConfig(max_range=config.max_range, min_range=config.min_range, deskew=config.deskew),
        mapping=MappingConfig(voxel_size=config.effective_voxel_size(),
                              max_points_per_voxel=config.max_points_per_voxel),
        registration=RegistrationConfig(max_num_iterations=config.max_num_iterations,
                                        convergence_criterion=config.convergence_criterion,
                                        max_num_threads=config.max_num_threads),
        adaptive_threshold=AdaptiveThresholdConfig(initial_threshold=config.initial_threshold,
                                                   min_motion_th=config.min_motion_th,
                                                   fixed_threshold=config.fixed_threshold),
    )


@dataclass(frozen=True, eq=False)
class OdometryStep:
    """Result of registering one scan.

    ``T_world_lidar`` is the lidar pose at the scan ``stamp``; ``points`` is the deskewed,
    range-cropped scan in that lidar frame and ``points_downsampled`` the same at KISS-ICP's map
    resolution (voxel / 2), or None when the backend does not compute it (the keyframe code
    then downsamples the keyframes only); ``deskewed`` says whether per-point times were used. ``information``
    (6x6, rotation first, body-frame tangent) is the registration's information when the backend
    computes one (LOAM); the pose graph derives its own keyframe-to-keyframe information.
    """

    stamp: float
    T_world_lidar: np.ndarray
    points: np.ndarray
    points_downsampled: np.ndarray | None
    deskewed: bool
    information: np.ndarray | None = None


def interpolate_in_sweep(T_end: np.ndarray, delta: np.ndarray, fraction: float) -> np.ndarray:
    """Pose at ``fraction`` of the sweep (0 = start, 1 = end) under constant velocity, given
    the end pose and the motion ``delta`` over one sweep: ``T_end @ Exp((fraction - 1) Log(delta))``."""
    xi = gtsam.Pose3.Logmap(gtsam.Pose3(delta))
    return T_end @ gtsam.Pose3.Expmap((fraction - 1.0) * xi).matrix()


class _KissICP(KissICP):
    """KissICP that keeps the map-resolution downsample (voxel / 2) of the last scan, so that
    keyframes need not downsample the scan a second time."""

    last_frame_downsample: np.ndarray | None = None

    def voxelize(self, iframe):
        source, frame_downsample = super().voxelize(iframe)
        self.last_frame_downsample = frame_downsample
        return source, frame_downsample


class KissOdometry:
    """KISS-ICP with the scan checks it lacks (all-equal point times abort it, empty scans)."""

    def __init__(self, config: LidarConfig) -> None:
        self.config = config
        self.kiss = _KissICP(kiss_config(config))
        # KISS-ICP's internal pose is at the sweep's last point time; this maps the scan-stamp
        # pose to it (identity without point times)
        self.T_stamp_end = np.eye(4)

    def register(self, scan: LidarScan) -> OdometryStep:
        """Register a scan; raises ScanError (state unchanged) when it cannot be used."""
        squared = np.einsum("ij,ij->i", scan.points, scan.points)
        n_in_range = int(np.count_nonzero((squared > self.config.min_range**2) & (squared < self.config.max_range**2)))
        if n_in_range < MIN_POINTS_IN_RANGE:
            raise ScanError(scan.source, f"only {n_in_range} points between {self.config.min_range} and "
                                         f"{self.config.max_range} m")
        use_times = self.config.deskew and scan.times is not None
        if use_times:
            check_point_times(scan)
            timestamps = scan.times
        else:
            timestamps = np.empty(0)
        delta_before = self.kiss.last_delta.copy()
        frame, _ = self.kiss.register_frame(scan.points, timestamps)
        T_end = self.kiss.last_pose.copy()
        downsampled = np.asarray(self.kiss.last_frame_downsample)
        if not use_times:
            self.T_stamp_end = np.eye(4)
            return OdometryStep(scan.stamp, T_end, np.asarray(frame), downsampled, False)
        # KISS-ICP deskews to the latest point time; move pose and points to the scan stamp.
        t_min, t_max = float(timestamps.min()), float(timestamps.max())
        fraction = (0.0 - t_min) / (t_max - t_min)
        T_stamp = interpolate_in_sweep(T_end, delta_before, fraction)
        T_stamp_end = np.linalg.inv(T_stamp) @ T_end
        self.T_stamp_end = T_stamp_end
        R, t = T_stamp_end[:3, :3], T_stamp_end[:3, 3]
        points = np.asarray(frame) @ R.T + t
        return OdometryStep(scan.stamp, T_stamp, points, downsampled @ R.T + t, True)
