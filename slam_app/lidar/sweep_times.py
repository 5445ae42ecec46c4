"""Per-point times of a spinning lidar's sweep from each point's azimuth, for scans stored
without a time field (KITTI ``.bin`` files): the sweep turns at a constant rate, so a point's
azimuth says when in the sweep it was measured (``lidar.sweep_times``)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from slam_app.config import SweepTimesConfig
from slam_app.types import LidarScan

MIN_AZIMUTH_COVERAGE = 0.9  # share of 360 one-degree bins a spinning scan fills (a 70 deg solid-state one: 0.2)
MIN_ORDERED_SHARE = 0.8  # share of consecutive points a small step apart that turn one way


def covers_a_turn(points: np.ndarray) -> bool:
    """Whether a scan is a spinning sweep stored in ring order: it fills the azimuth circle and
    its consecutive points turn one way (not a solid-state scan, a crop, or shuffled points)."""
    if len(points) < 100:
        return False
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    bins = np.unique(np.floor((azimuth + np.pi) / (2 * np.pi) * 360).astype(int)).size
    if bins < MIN_AZIMUTH_COVERAGE * 360:
        return False
    step = np.angle(np.exp(1j * np.diff(azimuth)))
    small = step[np.abs(step) < np.radians(5.0)]  # neighbours on one ring (a ring change jumps)
    if small.size < 0.5 * len(step):
        return False
    return max(np.mean(small > 0), np.mean(small < 0)) >= MIN_ORDERED_SHARE


def sweep_point_times(points: np.ndarray, config: SweepTimesConfig) -> np.ndarray:
    """Each point's time (s) relative to the scan stamp: the share of the turn from
    ``config.start_azimuth_deg`` in ``config.direction``, times ``config.period_s``, less where
    the stamp lies in the sweep (``config.stamp_fraction``)."""
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    sign = 1.0 if config.direction == "ccw" else -1.0
    share = np.mod(sign * (azimuth - np.radians(config.start_azimuth_deg)), 2 * np.pi) / (2 * np.pi)
    return (share - config.stamp_fraction) * config.period_s


def with_sweep_times(scan: LidarScan, config: SweepTimesConfig) -> LidarScan:
    """The scan with times from azimuth when it has none, the setting is on and it covers a
    turn; else the scan as it is."""
    if scan.times is not None or not config.enabled or not covers_a_turn(scan.points):
        return scan
    return replace(scan, times=sweep_point_times(scan.points, config))
