"""Lidar odometry through KISS-ICP's Python API."""

from __future__ import annotations

import gtsam
import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.config.config import DataConfig
from kiss_icp.kiss_icp import KissICP

from slam_app.config import LidarConfig
from slam_app.lidar.interface import OdometryStep
from slam_app.lidar.preprocess import check_point_times, check_points_in_range
from slam_app.types import LidarScan


def kiss_config(config: LidarConfig) -> KISSConfig:
    """Our lidar settings as a KISS-ICP config: its own sections as configured, its ``data``
    section from the range crop and deskewing every backend shares."""
    kiss = config.kiss
    return KISSConfig(
        data=DataConfig(max_range=config.max_range, min_range=config.min_range, deskew=config.deskew),
        mapping=kiss.mapping.model_copy(update={"voxel_size": config.effective_voxel_size()}),
        registration=kiss.registration,
        adaptive_threshold=kiss.adaptive_threshold,
    )


def interpolate_in_sweep(T_end: np.ndarray, delta: np.ndarray, fraction: float) -> np.ndarray:
    """Pose at ``fraction`` of the sweep (0 = start, 1 = end) under constant velocity, given
    the end pose and the motion ``delta`` over one sweep: ``T_end @ Exp((fraction - 1) Log(delta))``."""
    xi = gtsam.Pose3.Logmap(gtsam.Pose3(delta))
    return T_end @ gtsam.Pose3.Expmap((fraction - 1.0) * xi).matrix()


class _RecordedThreshold:
    """KISS-ICP's threshold estimator, keeping the model deviations it was fed: its state lives
    in C++ with no accessor, so a checkpoint rebuilds it by feeding them again (exact)."""

    def __init__(self, estimator) -> None:
        self.estimator = estimator
        self.deviations: list[np.ndarray] = []

    def get_threshold(self) -> float:
        return self.estimator.get_threshold()

    def update_model_deviation(self, model_deviation: np.ndarray) -> None:
        self.deviations.append(np.array(model_deviation, dtype=np.float64))
        self.estimator.update_model_deviation(model_deviation)


class _KissICP(KissICP):
    """KissICP that keeps the map-resolution downsample (voxel / 2) of the last scan, so that
    keyframes need not downsample the scan a second time, and the deviations its threshold saw."""

    last_frame_downsample: np.ndarray | None = None

    def __init__(self, config: KISSConfig) -> None:
        super().__init__(config)
        self.adaptive_threshold = _RecordedThreshold(self.adaptive_threshold)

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

    def __getstate__(self) -> dict:
        """For a checkpoint: the pybind parts (local map, threshold) as arrays."""
        kiss = self.kiss
        deviations = kiss.adaptive_threshold.deviations
        return {"config": self.config, "T_stamp_end": self.T_stamp_end, "last_pose": kiss.last_pose,
                "last_delta": kiss.last_delta, "map_points": kiss.local_map.point_cloud(),
                "deviations": np.stack(deviations) if deviations else np.empty((0, 4, 4))}

    def __setstate__(self, state: dict) -> None:
        """Rebuild from ``__getstate__``: the same voxels (each voxel's points in their order) and
        threshold, so registrations go on exactly as without the checkpoint."""
        self.__init__(state["config"])
        kiss = self.kiss
        kiss.local_map.add_points(state["map_points"])
        for deviation in state["deviations"]:
            kiss.adaptive_threshold.update_model_deviation(deviation)
        kiss.last_pose, kiss.last_delta = state["last_pose"], state["last_delta"]
        self.T_stamp_end = state["T_stamp_end"]

    def motion_guess(self) -> np.ndarray:
        return self.kiss.last_delta.copy()

    def set_motion_guess(self, T_delta: np.ndarray) -> None:
        self.kiss.last_delta = np.array(T_delta, dtype=np.float64)

    def set_pose_guess(self, T_world_lidar: np.ndarray) -> None:
        """Start the next registration at this pose of the next scan's stamp (KISS-ICP predicts
        ``last_pose @ last_delta`` at the sweep's end)."""
        self.kiss.last_delta = np.linalg.inv(self.kiss.last_pose) @ T_world_lidar @ self.T_stamp_end

    def summary(self) -> dict:
        return {"kind": "kiss"}

    def register(self, scan: LidarScan) -> OdometryStep:
        """Register a scan; raises ScanError (state unchanged) when it cannot be used."""
        check_points_in_range(scan, self.config.min_range, self.config.max_range)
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
