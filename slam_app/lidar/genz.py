"""Lidar odometry with GenZ-ICP's registration (the ``genz-icp`` package): point-to-plane where
the local map is planar, point-to-point where it is not, weighted by how structured the scene
is (made for corridors and other degenerate structure).

The steps are GenZ-ICP's own pipeline (``GenZICP::RegisterFrame``) built from its pybind
pieces (``lidar/genz_binding.py``), so that the state lives here: the motion guess can be set
(``set_motion_guess``: the IMU, the hybrids), the adaptive source voxel is this instance's (the
package keeps it in a process-wide static, shared by every instance), and a checkpoint restores
it exactly.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from slam_app.config import LidarConfig
from slam_app.lidar.field_of_view import sees_all_around
from slam_app.lidar.first_motion import first_motion, first_scan_points
from slam_app.lidar.genz_binding import genz, quiet_stdout, start_single_threaded, vectors
from slam_app.lidar.interface import OdometryStep
from slam_app.lidar.kiss import interpolate_in_sweep, sweep_fraction
from slam_app.lidar.last_scan import LastScan, checked_against_last_scan
from slam_app.lidar.other_backend import kiss_point_to_point
from slam_app.lidar.plane_icp import align_to_young_map
from slam_app.lidar.preprocess import check_point_times, check_points_in_range
from slam_app.lidar.self_check import (
    COARSE_FACTOR,
    COARSE_VOXEL,
    OTHER_BACKEND,
    SCAN_STARTS,
    make_self_check,
    restored_self_check,
)
from slam_app.pointcloud import transformed
from slam_app.types import LidarScan

MIN_VOXEL_M, MAX_VOXEL_M = 0.02, 2.0   # GenZ-ICP's clamp of the adaptive source voxel
MOVED_FACTOR = 5.0                     # GenZ-ICP: the threshold adapts once it moved 5 x min_motion_th
NO_CROP_M = 1e9


class GenzOdometry:
    """GenZ-ICP scan-to-map odometry (``lidar.odometry: genz``, settings in ``lidar.genz``)."""

    def __init__(self, config: LidarConfig) -> None:
        start_single_threaded()
        self.config = config
        g = config.genz
        self.local_map = genz._VoxelHashMap(g.voxel_size, config.max_range, g.map_cleanup_radius,
                                            g.planarity_threshold, g.max_points_per_voxel)
        self.registration = genz._Registration(g.max_num_iterations, g.convergence_criterion, 1)
        # no crop of its own: it crops before deskewing with the uncropped times (their indices
        # then point at other points); the range crop is done here, points and times together
        self.preprocessor = genz._Preprocessor(NO_CROP_M, 0.0, config.deskew, 1)
        self.threshold = genz._AdaptiveThreshold(g.initial_threshold, g.min_motion_th, config.max_range)
        self.threshold_log: list[np.ndarray | None] = []  # None = a threshold computed; a matrix = fed
        self.source_voxel = g.voxel_size
        self.first_pose: np.ndarray | None = None
        self.last_pose = np.eye(4)
        self.last_delta = np.eye(4)
        self.scans = 0
        self.guess_given = False  # set_motion_guess called since the last scan
        self.first_points: np.ndarray | None = None  # the first scan's, until the second registers
        self.pending_first: LidarScan | None = None  # the first scan with point times, until the second
        self.plane_scans = config.kiss_start.plane_scans  # young-map scans registered point-to-plane
        self.check = make_self_check(config.self_check, SCAN_STARTS)
        self.last_scan: LastScan | None = None  # the last scan's map points, for the self-check

    def __getstate__(self) -> dict:
        """For a checkpoint: the voxel map's points and the threshold's history as arrays."""
        return {"config": self.config, "map_points": np.asarray(self.local_map._point_cloud()),
                "threshold_log": self.threshold_log, "source_voxel": self.source_voxel,
                "first_pose": self.first_pose, "last_pose": self.last_pose, "last_delta": self.last_delta,
                "scans": self.scans, "guess_given": self.guess_given, "first_points": self.first_points,
                "pending_first": self.pending_first, "plane_scans": self.plane_scans, "check": self.check,
                "last_scan": None if self.last_scan is None else (self.last_scan.points, self.last_scan.T_world_lidar)}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["config"])
        self.local_map._add_points(vectors(state["map_points"]))
        for entry in state["threshold_log"]:
            self._threshold_step(entry)
        self.source_voxel = state["source_voxel"]
        self.first_pose, self.last_pose, self.last_delta = state["first_pose"], state["last_pose"], state["last_delta"]
        self.scans, self.guess_given, self.first_points = state["scans"], state["guess_given"], state["first_points"]
        self.pending_first, self.plane_scans = state["pending_first"], state["plane_scans"]
        self.check = restored_self_check(state.get("check"), self.check)
        if state.get("last_scan") is not None:
            self.last_scan = LastScan(*state["last_scan"])

    def _threshold_step(self, entry: np.ndarray | None) -> float | None:
        self.threshold_log.append(entry)
        if entry is None:
            return float(self.threshold._compute_threshold())
        self.threshold._update_model_deviation(entry)
        return None

    def _sigma(self) -> float:
        moved = self.first_pose is not None and np.linalg.norm(
            (np.linalg.inv(self.first_pose) @ self.last_pose)[:3, 3]) > MOVED_FACTOR * self.config.genz.min_motion_th
        return self._threshold_step(None) if moved else self.config.genz.initial_threshold

    def motion_guess(self) -> np.ndarray:
        return self.last_delta.copy()

    def set_motion_guess(self, T_delta: np.ndarray) -> None:
        self.last_delta = np.array(T_delta, dtype=np.float64)
        self.guess_given = True

    def summary(self) -> dict:
        out = {"kind": "genz", "source_voxel_m": self.source_voxel}
        if self.check is not None:
            out["self_check"] = self.check.summary()
        return out

    def _in_range(self, scan: LidarScan) -> tuple[np.ndarray, np.ndarray | None]:
        """The scan's points within the range crop and, when it deskews with point times, their
        times normalised over the sweep (GenZ-ICP deskews over [0, 1]); raises ScanError."""
        keep = check_points_in_range(scan, self.config.min_range, self.config.max_range)
        if not (self.config.deskew and scan.times is not None):
            return scan.points[keep], None
        check_point_times(scan)
        t_min, t_max = float(scan.times.min()), float(scan.times.max())
        return scan.points[keep], ((scan.times - t_min) / (t_max - t_min))[keep]

    def _deskewed(self, points: np.ndarray, times: np.ndarray | None, motion: np.ndarray) -> np.ndarray:
        """``points`` deskewed with ``motion`` over the sweep (to its middle); as they are without times."""
        if times is None:
            return points
        return np.asarray(self.preprocessor._preprocess(vectors(points), times, motion))

    def _downsample(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """LOCUS 2.0's adaptive voxel (aiming at desired_num_voxelized_points source points):
        the map's points and the registration's source."""
        points = vectors(frame)
        trial = np.asarray(genz._voxel_down_sample(points, self.source_voxel))
        voxel = self.source_voxel * len(trial) / self.config.genz.desired_num_voxelized_points
        voxel = float(np.clip(voxel, MIN_VOXEL_M, MAX_VOXEL_M))
        frame_downsample = np.asarray(genz._voxel_down_sample(points, max(0.5 * voxel, MIN_VOXEL_M)))
        self.source_voxel = voxel
        return frame_downsample, np.asarray(genz._voxel_down_sample(vectors(frame_downsample), voxel))

    def _map_first(self, frame: np.ndarray, T_world_lidar: np.ndarray) -> None:
        """The first scan into the empty map at ``T_world_lidar`` (its registration on an empty
        map returns the guess)."""
        frame_downsample, _ = self._downsample(frame)
        self._threshold_step(np.eye(4))
        self.local_map._update(vectors(frame_downsample), T_world_lidar)
        self.remember(frame_downsample, T_world_lidar)
        self.first_pose = self.last_pose = T_world_lidar.copy()
        self.last_delta = np.eye(4)
        self.first_points = first_scan_points(frame, self.config.effective_voxel_size())

    def remember(self, frame_downsample: np.ndarray, T_world_lidar: np.ndarray) -> None:
        """The scan just mapped, for the next one's self-check."""
        if self.check is not None:
            self.last_scan = LastScan(frame_downsample, T_world_lidar)

    def _own_starts(self, source: np.ndarray, frame_downsample: np.ndarray, T_guess: np.ndarray, sigma: float
                    ) -> dict[str, Callable[[], np.ndarray]]:
        """The self-check's starts GenZ-ICP makes itself: KISS-ICP's registration on this map's
        points, and its own at a coarse voxel (``self_check.other_starts``)."""
        coarse_voxel = min(COARSE_FACTOR * self.source_voxel, MAX_VOXEL_M)

        def other_backend() -> np.ndarray:
            # GenZ-ICP's own source (its adaptive voxel), not KISS-ICP's
            return kiss_point_to_point(source, np.asarray(self.local_map._point_cloud()), T_guess, self.config.kiss,
                                       self.config.effective_voxel_size(), self.config.max_range, sigma)

        def coarse() -> np.ndarray:
            points = np.asarray(genz._voxel_down_sample(vectors(frame_downsample), coarse_voxel))
            return self._align(points, T_guess, COARSE_FACTOR * sigma)

        return {OTHER_BACKEND: other_backend, COARSE_VOXEL: coarse}

    def _align(self, source: np.ndarray, T_start: np.ndarray, sigma: float) -> np.ndarray:
        with quiet_stdout():
            return np.asarray(self.registration._align_points_to_map(
                vectors(source), self.local_map, T_start, 3.0 * sigma, sigma / 3.0))

    @staticmethod
    def _follows(first: LidarScan, scan: LidarScan) -> bool:
        """Whether ``scan`` comes one sweep after ``first`` (within half a sweep)."""
        sweep = float(np.ptp(first.times))
        return scan.times is not None and abs((scan.stamp - first.stamp) - sweep) <= 0.5 * sweep

    def register(self, scan: LidarScan) -> OdometryStep:
        """Register a scan; raises ScanError (state unchanged) when it cannot be used.

        With per-point times, the first scan is mapped once the second gives the motion to
        deskew it with (the first motion searched, ``lidar/first_motion.py``): the second
        scan's step carries it again as ``first_scan_again``. Without, the first scan is mapped
        as it is and the first motion is searched from it."""
        points, times = self._in_range(scan)
        voxel_m = self.config.effective_voxel_size()
        first_again = None
        if self.scans == 0:
            self.scans = 1
            if not sees_all_around(scan.points):
                self.plane_scans = 0
            if times is not None:  # mapped with the second scan
                self.pending_first = scan
                return OdometryStep(scan.stamp, np.eye(4), points, None, False)
            self._map_first(points, np.eye(4))
            return OdometryStep(scan.stamp, np.eye(4), points, None, False)
        if self.pending_first is not None:
            first, self.pending_first = self.pending_first, None
            first_points, first_times = self._in_range(first)
            if self._follows(first, scan) and not self.guess_given:
                T_delta = first_motion(first_scan_points(first_points, voxel_m), points, voxel_m)
                # the first scan's mid-sweep pose, its stamp at the origin
                T_mid = interpolate_in_sweep(np.eye(4), T_delta, 1.5 - sweep_fraction(first.times))
                first_frame = self._deskewed(first_points, first_times, T_delta)
                self._map_first(first_frame, T_mid)
                self.last_delta = T_delta
                self.guess_given = True
                first_again = OdometryStep(first.stamp, np.eye(4), transformed(first_frame, T_mid), None, True)
            else:  # a scan lost or skipped between (or a guess given): the first mapped as it is
                self._map_first(first_points, np.eye(4))
                if not self.guess_given:  # no velocity yet: the first motion searched
                    self.last_delta = first_motion(self.first_points, points, voxel_m)
        elif self.scans == 1 and not self.guess_given and self.first_points is not None:
            # no velocity yet and none given: the first motion searched
            self.last_delta = first_motion(self.first_points, points, voxel_m)
        deskew_motion = self.last_delta.copy()
        frame = self._deskewed(points, times, deskew_motion)
        frame_downsample, source = self._downsample(frame)
        sigma = self._sigma()
        initial_guess = self.last_pose @ self.last_delta
        if self.scans <= self.plane_scans:
            # the young map of a sensor that sees all around: its ground rings hold GenZ-ICP's
            # point-to-point part near no motion (0.2 m short of the simulator's 0.47 m first
            # step, and every later pose as far behind), as they do KISS-ICP's (lidar.kiss_start)
            new_pose = align_to_young_map(source, np.asarray(self.local_map._point_cloud()), initial_guess, sigma,
                                          self.config.effective_voxel_size())
        else:
            new_pose = self._align(source, initial_guess, sigma)
            if self.check is not None and self.last_scan is not None:
                new_pose = checked_against_last_scan(
                    self.check, self.last_scan, source, frame_downsample, new_pose, initial_guess,
                    lambda T: self._align(source, T, sigma),
                    self._own_starts(source, frame_downsample, initial_guess, sigma),
                    self.config.effective_voxel_size())
        self._threshold_step(np.linalg.inv(initial_guess) @ new_pose)
        self.local_map._update(vectors(frame_downsample), new_pose)
        self.remember(frame_downsample, new_pose)
        self.last_delta = np.linalg.inv(self.last_pose) @ new_pose
        self.last_pose = new_pose
        self.first_points = None
        self.guess_given = False
        self.scans += 1
        # the keyframes are not GenZ-ICP's map downsample: its voxel adapts to keep ~2000 source
        # points (1.65 m on the simulator), too sparse to verify loops on; they get the lidar voxel's
        if times is None:
            return OdometryStep(scan.stamp, new_pose.copy(), frame, None, False)
        # GenZ-ICP deskews to the sweep's middle, where the registered pose lies; move pose and
        # points to the scan stamp, at its own fraction of the sweep
        T_stamp = interpolate_in_sweep(new_pose, deskew_motion, sweep_fraction(scan.times) + 0.5)
        T_stamp_mid = np.linalg.inv(T_stamp) @ new_pose
        return OdometryStep(scan.stamp, T_stamp, transformed(frame, T_stamp_mid), None, True,
                            first_scan_again=first_again)
