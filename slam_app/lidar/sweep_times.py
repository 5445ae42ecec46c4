"""Per-point times of a spinning lidar's sweep from each point's azimuth, for scans stored
without a time field (KITTI ``.bin`` files): the sweep turns at a constant rate, so a point's
azimuth says when in the sweep it was measured (``lidar.sweep_times``)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from slam_app.config import SweepTimesConfig
from slam_app.lidar.field_of_view import ALL_AROUND_MIN_DEG, horizontal_coverage_deg
from slam_app.types import LidarScan


def _times(azimuth: np.ndarray, config: SweepTimesConfig) -> np.ndarray:
    sign = 1.0 if config.direction == "ccw" else -1.0
    share = np.mod(sign * (azimuth - np.radians(config.start_azimuth_deg)), 2 * np.pi) / (2 * np.pi)
    return (share - config.stamp_fraction) * config.period_s


def sweep_point_times(points: np.ndarray, config: SweepTimesConfig) -> np.ndarray:
    """Each point's time (s) relative to the scan stamp: the share of the turn from
    ``config.start_azimuth_deg`` in ``config.direction``, times ``config.period_s``, less where
    the stamp lies in the sweep (``config.stamp_fraction``)."""
    return _times(np.arctan2(points[:, 1], points[:, 0]), config)


def with_sweep_times(scan: LidarScan, config: SweepTimesConfig) -> LidarScan:
    """The scan with times from azimuth when it has none, the setting is on and it sees all
    around (a spinning sensor's sweep; a solid-state one's 70 deg get none); else the scan as
    it is."""
    if scan.times is not None or not config.enabled or len(scan.points) == 0:
        return scan
    azimuth = np.arctan2(scan.points[:, 1], scan.points[:, 0])  # once, for the check and the times
    if horizontal_coverage_deg(azimuth) < ALL_AROUND_MIN_DEG:
        return scan
    return replace(scan, times=_times(azimuth, config))
