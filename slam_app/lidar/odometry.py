"""Lidar odometry backends behind one interface: ``register(scan) -> OdometryStep``.

``kiss`` is KISS-ICP, ``loam`` the edge / plane feature registration, ``hybrid`` both in the
order ``lidar.loam.hybrid_order`` names: the first gives the coarse motion, the second refines;
``genz`` is GenZ-ICP.
"""

from __future__ import annotations

import numpy as np

from slam_app.choices import OdometryKind
from slam_app.config import LidarConfig
from slam_app.lidar.genz import GenzOdometry
from slam_app.lidar.interface import Odometry, OdometryStep
from slam_app.lidar.kiss import KissOdometry
from slam_app.lidar.loam.odometry import LoamOdometry
from slam_app.types import LidarScan


class HybridOdometry:
    """KISS-ICP and LOAM one after the other on every scan.

    ``kiss_then_loam``: KISS-ICP's scan-to-map motion (relative: its own frame drifts apart
    from LOAM's) seeds the LOAM registration, whose pose is the output. ``loam_then_kiss``: the
    LOAM pose seeds KISS-ICP (through its constant-velocity guess), whose pose is the output and
    also goes into the LOAM map."""

    def __init__(self, config: LidarConfig) -> None:
        self.order = config.loam.hybrid_order
        self.kiss = KissOdometry(config, self_checked=False)  # LOAM's part is checked
        self.loam = LoamOdometry(config)
        self._T_kiss_last: np.ndarray | None = None

    def register(self, scan: LidarScan) -> OdometryStep:
        prepared, T_loam_guess = self.loam.start(scan)
        features = self.loam.features(prepared.points, prepared.rings)
        if self.order == "kiss_then_loam":
            kiss_step = self.kiss.register(scan)
            if self._T_kiss_last is None:
                guess = kiss_step.T_world_lidar
            else:
                guess = self.loam.T_last @ np.linalg.inv(self._T_kiss_last) @ kiss_step.T_world_lidar
            self._T_kiss_last = kiss_step.T_world_lidar
            step = self.loam.finish(scan, prepared, features, self.loam.refine(features, guess, prepared))
            return OdometryStep(step.stamp, step.T_world_lidar, kiss_step.points, kiss_step.points_downsampled,
                                kiss_step.deskewed, step.information, kiss_step.first_scan_again)
        T_loam, information = self.loam.refine(features, T_loam_guess, prepared)
        self.kiss.set_pose_guess(T_loam)
        kiss_step = self.kiss.register(scan)
        self.loam.finish(scan, prepared, features, (kiss_step.T_world_lidar, information))
        return OdometryStep(kiss_step.stamp, kiss_step.T_world_lidar, kiss_step.points,
                            kiss_step.points_downsampled, kiss_step.deskewed, information, kiss_step.first_scan_again)


    def motion_guess(self) -> np.ndarray:
        """KISS-ICP's (the IMU's rotation seeds it; in ``loam_then_kiss`` LOAM's pose replaces it)."""
        return self.kiss.motion_guess()

    def set_motion_guess(self, T_delta: np.ndarray) -> None:
        self.kiss.set_motion_guess(T_delta)

    def summary(self) -> dict:
        loam = self.loam.summary()
        loam.pop("kind")
        return {"kind": "hybrid", "order": self.order, **loam}


def make_odometry(config: LidarConfig) -> Odometry:
    if config.odometry == OdometryKind.loam:
        return LoamOdometry(config)
    if config.odometry == OdometryKind.hybrid:
        return HybridOdometry(config)
    if config.odometry == OdometryKind.genz:
        return GenzOdometry(config)
    return KissOdometry(config)
