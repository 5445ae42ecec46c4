"""Lidar odometry backends behind one interface: ``register(scan) -> OdometryStep``.

``kiss`` is KISS-ICP, ``loam`` the edge / plane feature registration, ``hybrid`` both in the
order ``lidar.loam.hybrid_order`` names: the first gives the coarse motion, the second refines.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from slam_app.config import LidarConfig
from slam_app.lidar.kiss import KissOdometry, OdometryStep
from slam_app.lidar.loam.odometry import LoamOdometry
from slam_app.types import LidarScan


class Odometry(Protocol):
    def register(self, scan: LidarScan) -> OdometryStep: ...


class HybridOdometry:
    """KISS-ICP and LOAM one after the other on every scan.

    ``kiss_then_loam``: KISS-ICP's scan-to-map motion (relative: its own frame drifts apart
    from LOAM's) seeds the LOAM registration, whose pose is the output. ``loam_then_kiss``: the
    LOAM pose seeds KISS-ICP (through its constant-velocity guess), whose pose is the output and
    also goes into the LOAM map."""

    def __init__(self, config: LidarConfig) -> None:
        self.order = config.loam.hybrid_order
        self.kiss = KissOdometry(config)
        self.loam = LoamOdometry(config)
        self._T_kiss_last: np.ndarray | None = None

    def register(self, scan: LidarScan) -> OdometryStep:
        points, rings, deskewed = self.loam.prepare(scan)
        features = self.loam.features(points, rings)
        if self.order == "kiss_then_loam":
            kiss_step = self.kiss.register(scan)
            if self._T_kiss_last is None:
                guess = kiss_step.T_world_lidar
            else:
                guess = self.loam.T_last @ np.linalg.inv(self._T_kiss_last) @ kiss_step.T_world_lidar
            self._T_kiss_last = kiss_step.T_world_lidar
            step = self.loam.finish(scan, points, features, self.loam.refine(features, guess), deskewed)
            return OdometryStep(step.stamp, step.T_world_lidar, kiss_step.points, kiss_step.points_downsampled,
                                kiss_step.deskewed, step.information)
        T_loam, information = self.loam.refine(features, self.loam.T_last @ self.loam.delta)
        kiss = self.kiss.kiss
        # KISS-ICP's initial guess is last_pose @ last_delta: make it the LOAM pose
        kiss.last_delta = np.linalg.inv(kiss.last_pose) @ T_loam @ self.kiss.T_stamp_end
        kiss_step = self.kiss.register(scan)
        self.loam.finish(scan, points, features, (kiss_step.T_world_lidar, information), deskewed)
        return OdometryStep(kiss_step.stamp, kiss_step.T_world_lidar, kiss_step.points,
                            kiss_step.points_downsampled, kiss_step.deskewed, information)


def make_odometry(config: LidarConfig) -> Odometry:
    if config.odometry == "loam":
        return LoamOdometry(config)
    if config.odometry == "hybrid":
        return HybridOdometry(config)
    return KissOdometry(config)
