"""What every lidar odometry backend offers (``kiss``, ``loam``, ``hybrid``) and what it returns."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from slam_app.types import LidarScan


@dataclass(frozen=True, eq=False)
class OdometryStep:
    """Result of registering one scan.

    ``T_world_lidar`` is the lidar pose at the scan ``stamp``; ``points`` is the deskewed,
    range-cropped scan in that lidar frame and ``points_downsampled`` the same at KISS-ICP's map
    resolution (voxel / 2), or None when the backend does not compute it (the keyframe code
    then downsamples the keyframes only); ``deskewed`` says whether per-point times were used. ``information``
    (6x6, rotation first, body-frame tangent) is the registration's information when the backend
    computes one (LOAM); the pose graph derives its own keyframe-to-keyframe information.
    ``first_scan_again`` (on the second scan's step only, from a backend that searches the first
    motion) is the first scan registered again: the same pose, its points deskewed with the
    motion the second scan gave.
    """

    stamp: float
    T_world_lidar: np.ndarray
    points: np.ndarray
    points_downsampled: np.ndarray | None
    deskewed: bool
    information: np.ndarray | None = None
    first_scan_again: OdometryStep | None = None


class Odometry(Protocol):
    """Scan-to-map lidar odometry. ``register`` raises ScanError (state unchanged) for a scan
    it cannot use."""

    def register(self, scan: LidarScan) -> OdometryStep: ...

    def motion_guess(self) -> np.ndarray:
        """The motion over the next scan step (4x4, lidar frame) the next registration starts
        from: the constant-velocity prediction unless ``set_motion_guess`` replaced it."""
        ...

    def set_motion_guess(self, T_delta: np.ndarray) -> None:
        """Start the next registration from this motion over the scan step (e.g. the IMU's)."""
        ...

    def summary(self) -> dict:
        """What the backend did, for metrics.json (at least its ``kind``)."""
        ...
