"""LOAM-style lidar odometry with the interface of the KISS-ICP backend (``register(scan)`` ->
``OdometryStep`` with the pose and a 6x6 information matrix)."""

from __future__ import annotations

import logging

import gtsam
import numpy as np

from slam_app.config import LidarConfig
from slam_app.errors import ScanError
from slam_app.lidar.first_motion import first_motion, first_scan_points
from slam_app.lidar.interface import OdometryStep
from slam_app.lidar.loam.features import Features, extract_features, resolve_sensor
from slam_app.lidar.loam.registration import FeatureMap, register
from slam_app.lidar.preprocess import check_point_times, check_points_in_range
from slam_app.types import LidarScan

log = logging.getLogger(__name__)


def right_information(hessian_left: np.ndarray, T_world_lidar: np.ndarray, rmse: float, matches: int,
                      effective_points: float = 100.0, min_sigma: float = 0.05) -> np.ndarray:
    """The registration Hessian (left, world-frame perturbation) as an information matrix in the
    pose's right (body-frame) tangent space, as gtsam uses: ``Ad^T H Ad``; scaled like
    ``registration_information``: shape from the geometry, size from the residual RMSE, with
    ``effective_points`` independent measurements."""
    adjoint = gtsam.Pose3(T_world_lidar).AdjointMap()
    H = adjoint.T @ hessian_left @ adjoint
    sigma = max(rmse if np.isfinite(rmse) else 1.0, min_sigma)
    return H / max(matches, 1) * effective_points / sigma**2


class LoamOdometry:
    """Features per scan, scan-to-map registration from a constant-velocity prediction, map update."""

    def __init__(self, config: LidarConfig) -> None:
        self.config = config
        self.loam = config.loam
        self.map = FeatureMap(self.loam)
        self.T_last = np.eye(4)
        self.delta = np.eye(4)  # motion of the last scan step (lidar frame)
        self.last_stamp: float | None = None
        self.scans = 0
        self.sensor: str | None = None
        self.still_chosen = 0  # scans where the no-motion start won (still_hypothesis_margin)
        self.guess_given = False  # set_motion_guess called since the last scan
        self.first_points: np.ndarray | None = None  # the first scan's, until the second registers

    def motion_guess(self) -> np.ndarray:
        return self.delta.copy()

    def set_motion_guess(self, T_delta: np.ndarray) -> None:
        self.delta = np.array(T_delta, dtype=np.float64)
        self.guess_given = True

    def summary(self) -> dict:
        return {"kind": "loam", "loam_still_start_chosen": self.still_chosen}

    def predicted_pose(self, points: np.ndarray) -> np.ndarray:
        """Where the next registration starts: the constant-velocity prediction, or on the second
        scan (no velocity yet, none given) the first motion searched (``lidar/first_motion.py``)."""
        if self.scans == 1 and not self.guess_given and self.first_points is not None:
            return self.T_last @ first_motion(self.first_points, points, self.config.effective_voxel_size())
        return self.T_last @ self.delta

    def prepare(self, scan: LidarScan) -> tuple[np.ndarray, np.ndarray | None, bool]:
        """Range-cropped (and, with point times, constant-velocity deskewed to the scan stamp)
        points and their rings."""
        keep = check_points_in_range(scan, self.config.min_range, self.config.max_range)
        points = scan.points[keep]
        rings = None if scan.rings is None else scan.rings[keep]
        deskewed = False
        if self.config.deskew and scan.times is not None and self.last_stamp is not None:
            check_point_times(scan)
            times = scan.times[keep]
            period = max(scan.stamp - self.last_stamp, 1e-3)
            twist = gtsam.Pose3.Logmap(gtsam.Pose3(self.delta)) / period  # per second, body frame
            points = _deskew(points, times, twist)
            deskewed = True
        return points, rings, deskewed

    def features(self, points: np.ndarray, rings: np.ndarray | None) -> Features:
        if self.sensor is None:
            self.sensor = resolve_sensor(self.loam, points, rings)
            log.info("LOAM features: sensor model %s", self.sensor)
        return extract_features(points, self.loam, rings, self.sensor)

    def register(self, scan: LidarScan) -> OdometryStep:
        points, rings, deskewed = self.prepare(scan)
        features = self.features(points, rings)
        if len(features.edges) + len(features.planes) < 10:
            raise ScanError(scan.source, f"only {len(features.edges)} edge and {len(features.planes)} planar features")
        return self.finish(scan, points, features, self.refine(features, self.predicted_pose(points)), deskewed)

    def refine(self, features: Features, T_guess: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Registration from ``T_guess`` (first scan: the guess itself) -> pose, information.

        With ``still_hypothesis_margin``, a second registration starts from the last pose, and
        wins when it matches clearly more features: a wrong constant-velocity guess (a hand-held
        sensor that stops turning) otherwise converges to a wrong minimum with fewer matches."""
        if len(self.map) == 0:
            return T_guess, None
        result = register(features, self.map, T_guess, self.loam)
        margin = self.loam.still_hypothesis_margin
        if margin is not None and self.scans > 1:
            still = register(features, self.map, self.T_last, self.loam)
            if still.matches > margin * result.matches:
                result = still
                self.still_chosen += 1
        information = right_information(result.hessian, result.T_world_lidar, result.rmse, result.matches)
        return result.T_world_lidar, information

    def finish(self, scan: LidarScan, points: np.ndarray, features: Features,
               pose: tuple[np.ndarray, np.ndarray | None], deskewed: bool) -> OdometryStep:
        T, information = pose
        self.map.add(features, T)
        self.delta = np.linalg.inv(self.T_last) @ T if self.scans else np.eye(4)
        self.T_last = T
        self.last_stamp = scan.stamp
        self.first_points = first_scan_points(points, self.config.effective_voxel_size()) if self.scans == 0 else None
        self.guess_given = False
        self.scans += 1
        return OdometryStep(scan.stamp, T, points, None, deskewed, information)


def _deskew(points: np.ndarray, times: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Move each point from its firing time (s after the stamp) to the stamp under a constant
    body-frame ``twist`` (rotation first, per second): first-order, as the motion in one sweep is small."""
    omega, velocity = twist[:3], twist[3:]
    tau = times[:, None]
    return points + tau * (np.cross(omega, points) + velocity)
