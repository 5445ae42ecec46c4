"""Lidar odometry through KISS-ICP's Python API."""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.config.config import DataConfig
from kiss_icp.kiss_icp import KissICP

from slam_app.config import GenzConfig, LidarConfig
from slam_app.lidar.field_of_view import sees_all_around
from slam_app.lidar.interface import OdometryStep
from slam_app.lidar.last_scan import LastScan, checked_against_last_scan
from slam_app.lidar.other_backend import KISS_SOURCE_VOXEL, genz_adaptive
from slam_app.lidar.plane_icp import align_to_young_map
from slam_app.lidar.preprocess import check_point_times, check_points_in_range
from slam_app.lidar.self_check import (
    ALL_STARTS,
    COARSE_FACTOR,
    COARSE_VOXEL,
    OTHER_BACKEND,
    SelfCheck,
    make_self_check,
    restored_self_check,
)
from slam_app.pointcloud import transformed, voxel_downsample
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


def sweep_fraction(times: np.ndarray) -> float:
    """Where the scan stamp (time 0) lies in the sweep, as KISS-ICP's deskewing normalises the
    point times (0 = first point, 1 = last)."""
    t_min, t_max = float(times.min()), float(times.max())
    return (0.0 - t_min) / (t_max - t_min)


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
    keyframes need not downsample the scan a second time, and the deviations its threshold saw;
    its first ``plane_scans`` scans after the first are registered point-to-plane (see
    ``KissStartConfig``), the rest as KISS-ICP does, each then self-checked against the last
    scan once ``start_checking`` gave it a check (``lidar/self_check.py``)."""

    last_frame_downsample: np.ndarray | None = None

    def __init__(self, config: KISSConfig, genz_config: GenzConfig, plane_scans: int = 0) -> None:
        super().__init__(config)
        self.genz_config = genz_config  # the other backend's settings, for the self-check's start
        self.adaptive_threshold = _RecordedThreshold(self.adaptive_threshold)
        self.plane_scans = plane_scans
        self.scans_mapped = 0
        self.check: SelfCheck | None = None
        self.last_scan: LastScan | None = None

    def start_checking(self, check: SelfCheck) -> None:
        """Self-check every later registration with ``check``, from the last scan on."""
        self.check = check
        if self.last_frame_downsample is not None:
            self.last_scan = LastScan(self.last_frame_downsample, self.last_pose)

    def voxelize(self, iframe):
        source, frame_downsample = super().voxelize(iframe)
        self.last_frame_downsample = frame_downsample
        return source, frame_downsample

    def register_frame(self, frame, timestamps):
        """KissICP.register_frame's steps: the alignment point-to-plane on a young map, and
        self-checked after it."""
        young = 0 < self.scans_mapped <= self.plane_scans
        self.scans_mapped += 1
        frame = self.preprocessor.preprocess(frame, timestamps, self.last_delta)
        source, frame_downsample = self.voxelize(frame)
        sigma = self.adaptive_threshold.get_threshold()
        initial_guess = self.last_pose @ self.last_delta
        if young:
            new_pose = align_to_young_map(source, self.local_map.point_cloud(), initial_guess, sigma,
                                          self.config.mapping.voxel_size)
        else:
            new_pose = self._align(source, initial_guess, sigma)
            if self.check is not None and self.last_scan is not None:
                new_pose = checked_against_last_scan(
                    self.check, self.last_scan, source, frame_downsample, new_pose, initial_guess,
                    lambda T: self._align(source, T, sigma), self._own_starts(source, initial_guess, sigma),
                    self.config.mapping.voxel_size)
        self.adaptive_threshold.update_model_deviation(np.linalg.inv(initial_guess) @ new_pose)
        self.local_map.update(frame_downsample, new_pose)
        self.last_delta = np.linalg.inv(self.last_pose) @ new_pose
        self.last_pose = new_pose
        if self.check is not None:
            self.last_scan = LastScan(frame_downsample, new_pose)
        return frame, source

    def _own_starts(self, source: np.ndarray, T_guess: np.ndarray, sigma: float) -> dict[str, Callable[[], np.ndarray]]:
        """The self-check's starts KISS-ICP makes itself: GenZ-ICP's registration on this map's
        points, and its own at a coarse voxel (``self_check.other_starts``)."""
        coarse_voxel = COARSE_FACTOR * KISS_SOURCE_VOXEL * self.config.mapping.voxel_size
        return {OTHER_BACKEND: lambda: genz_adaptive(source, self.local_map.point_cloud(), T_guess, self.genz_config,
                                                     self.config.data.max_range, sigma),
                COARSE_VOXEL: lambda: self._align(voxel_downsample(source, coarse_voxel), T_guess,
                                                  COARSE_FACTOR * sigma)}

    def _align(self, source: np.ndarray, T_start: np.ndarray, sigma: float) -> np.ndarray:
        return self.registration.align_points_to_map(points=source, voxel_map=self.local_map, initial_guess=T_start,
                                                     max_correspondance_distance=3 * sigma, kernel=sigma)


FIRST_MOTION_PASSES = 6
FIRST_MOTION_TOLERANCE_M = 0.005  # and 1e-3 rad: the first motion has stopped changing


class KissOdometry:
    """KISS-ICP with the scan checks it lacks (all-equal point times abort it, empty scans) and
    the self-check (``lidar.self_check``, unless ``self_checked`` is False: a hybrid checks
    its LOAM part)."""

    def __init__(self, config: LidarConfig, self_checked: bool = True) -> None:
        self.config = config
        self.check = make_self_check(config.self_check, ALL_STARTS) if self_checked else None
        # young-map scans registered point-to-plane: ground rings come from a spinning lidar,
        # so the first scan decides (a sensor that does not see all around gets none)
        self.plane_scans = config.kiss_start.plane_scans
        self.kiss = self._new_kiss()
        # KISS-ICP's internal pose is at the sweep's last point time; this maps the scan-stamp
        # pose to it (identity without point times)
        self.T_stamp_end = np.eye(4)
        # the first scan while it is the only one, when it has point times: the second scan
        # gives the motion to map it again with (see register)
        self.first_scan: LidarScan | None = None

    def _new_kiss(self, checked: bool = True) -> _KissICP:
        kiss = _KissICP(kiss_config(self.config), self.config.genz, self.plane_scans)
        if checked and self.check is not None:
            kiss.start_checking(self.check)
        return kiss

    def __getstate__(self) -> dict:
        """For a checkpoint: the pybind parts (local map, threshold) as arrays."""
        kiss = self.kiss
        deviations = kiss.adaptive_threshold.deviations
        return {"config": self.config, "check": self.check, "last_frame_downsample": kiss.last_frame_downsample,
                "T_stamp_end": self.T_stamp_end, "last_pose": kiss.last_pose,
                "first_scan": self.first_scan, "plane_scans": self.plane_scans, "scans_mapped": kiss.scans_mapped,
                "last_delta": kiss.last_delta, "map_points": kiss.local_map.point_cloud(),
                "deviations": np.stack(deviations) if deviations else np.empty((0, 4, 4))}

    def __setstate__(self, state: dict) -> None:
        """Rebuild from ``__getstate__``: the same voxels (each voxel's points in their order) and
        threshold, so registrations go on exactly as without the checkpoint."""
        self.__init__(state["config"])
        self.check = restored_self_check(state.get("check"), self.check)
        self.plane_scans = state.get("plane_scans", self.plane_scans)
        self.kiss = kiss = self._new_kiss(checked=False)
        kiss.local_map.add_points(state["map_points"])
        for deviation in state["deviations"]:
            kiss.adaptive_threshold.update_model_deviation(deviation)
        kiss.last_pose, kiss.last_delta = state["last_pose"], state["last_delta"]
        kiss.last_frame_downsample = state.get("last_frame_downsample")
        if self.check is not None:
            kiss.start_checking(self.check)
        # a checkpoint from before the start was searched: past the start, no young map
        kiss.scans_mapped = state.get("scans_mapped", kiss.plane_scans + 1)
        self.T_stamp_end = state["T_stamp_end"]
        self.first_scan = state.get("first_scan")

    def motion_guess(self) -> np.ndarray:
        return self.kiss.last_delta.copy()

    def set_motion_guess(self, T_delta: np.ndarray) -> None:
        self.kiss.last_delta = np.array(T_delta, dtype=np.float64)

    def set_pose_guess(self, T_world_lidar: np.ndarray) -> None:
        """Start the next registration at this pose of the next scan's stamp (KISS-ICP predicts
        ``last_pose @ last_delta`` at the sweep's end)."""
        self.kiss.last_delta = np.linalg.inv(self.kiss.last_pose) @ T_world_lidar @ self.T_stamp_end

    def summary(self) -> dict:
        out = {"kind": "kiss"}
        if self.check is not None:
            out["self_check"] = self.check.summary()
        return out

    def _search_first_motion(self, scan: LidarScan) -> tuple[np.ndarray, np.ndarray, OdometryStep]:
        """Register the second scan while searching the motion the first two share.

        The first scan was mapped with no motion to deskew it with. From the motion the second
        scan's registration gives, both scans are deskewed again and registered again in a
        fresh KISS-ICP (the first scan at its stamp = the world origin), until the motion stops
        changing (at most ``FIRST_MOTION_PASSES`` times). Returns the motion the second scan was
        deskewed with, its deskewed points, and the first scan's step again (pose: the origin).
        """
        first = self.first_scan
        f0 = sweep_fraction(first.times)
        T_delta = self.kiss.last_delta.copy()
        for _ in range(FIRST_MOTION_PASSES):
            kiss = self._new_kiss(checked=False)
            T_stamp0_end0 = np.linalg.inv(interpolate_in_sweep(np.eye(4), T_delta, f0))
            # on the empty map KISS-ICP keeps its prediction last_pose @ last_delta
            kiss.last_pose, kiss.last_delta = np.linalg.inv(T_delta) @ T_stamp0_end0, T_delta
            first_frame, _ = kiss.register_frame(first.points, first.times)
            first_downsampled = np.asarray(kiss.last_frame_downsample)
            frame, _ = kiss.register_frame(scan.points, scan.times)
            T_delta_found = np.linalg.inv(T_stamp0_end0) @ kiss.last_pose
            change = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(T_delta) @ T_delta_found))
            delta_used, T_delta, self.kiss = T_delta, T_delta_found, kiss
            if np.linalg.norm(change[3:]) < FIRST_MOTION_TOLERANCE_M and np.linalg.norm(change[:3]) < 1e-3:
                break
        if self.check is not None:
            self.kiss.start_checking(self.check)
        first_step = OdometryStep(first.stamp, np.eye(4), transformed(first_frame, T_stamp0_end0),
                                  transformed(first_downsampled, T_stamp0_end0), True)
        return delta_used, frame, first_step

    def _follows_first_scan(self, scan: LidarScan) -> bool:
        """Whether ``scan`` comes one sweep after the first (within half a sweep), so that the
        motion between their stamps is one sweep's."""
        sweep = float(np.ptp(self.first_scan.times))
        return scan.times is not None and abs((scan.stamp - self.first_scan.stamp) - sweep) <= 0.5 * sweep

    def register(self, scan: LidarScan) -> OdometryStep:
        """Register a scan; raises ScanError (state unchanged) when it cannot be used."""
        check_points_in_range(scan, self.config.min_range, self.config.max_range)
        use_times = self.config.deskew and scan.times is not None
        if use_times:
            check_point_times(scan)
            timestamps = scan.times
        else:
            timestamps = np.empty(0)
        if self.kiss.scans_mapped == 0 and not sees_all_around(scan.points):
            self.plane_scans = self.kiss.plane_scans = 0
        first_step = None
        if self.first_scan is not None and not self._follows_first_scan(scan):
            self.first_scan = None  # a scan lost or skipped between: no one-sweep motion to search
        if use_times and self.first_scan is not None and self.config.kiss_start.search_first_motion:
            delta_before, frame, first_step = self._search_first_motion(scan)
        else:
            delta_before = self.kiss.last_delta.copy()
            frame, _ = self.kiss.register_frame(scan.points, timestamps)
        searching = use_times and self.config.kiss_start.search_first_motion
        self.first_scan = scan if searching and self.kiss.scans_mapped == 1 else None
        T_end = self.kiss.last_pose.copy()
        downsampled = np.asarray(self.kiss.last_frame_downsample)
        if not use_times:
            self.T_stamp_end = np.eye(4)
            return OdometryStep(scan.stamp, T_end, np.asarray(frame), downsampled, False)
        # KISS-ICP deskews to the latest point time; move pose and points to the scan stamp.
        fraction = sweep_fraction(timestamps)
        T_stamp = interpolate_in_sweep(T_end, delta_before, fraction)
        T_stamp_end = np.linalg.inv(T_stamp) @ T_end
        self.T_stamp_end = T_stamp_end
        return OdometryStep(scan.stamp, T_stamp, transformed(frame, T_stamp_end), transformed(downsampled, T_stamp_end),
                            True, first_scan_again=first_step)
