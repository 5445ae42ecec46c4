"""Per-point times of a spinning lidar's sweep from each point's azimuth, for scans stored
without a time field (KITTI ``.bin`` files): the sweep turns at a constant rate, so a point's
azimuth says when in the sweep it was measured."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_AZIMUTH_COVERAGE = 0.9  # share of 360 deg a spinning scan covers (a 70 deg solid-state one: 0.2)
MIN_ORDERED_SHARE = 0.8  # share of consecutive points a step apart in one turning direction


@dataclass(frozen=True)
class SweepOrder:
    """How a scan's points lie in its sweep, read from the point order: ``direction`` +1 when
    the azimuth grows from one point to the next (counter-clockwise seen from above), -1 when
    it falls; ``start_azimuth`` (rad) where the point order begins."""

    direction: int
    start_azimuth: float


def _wrapped(angle: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * angle))


def sweep_order(points: np.ndarray) -> SweepOrder | None:
    """The sweep order of a spinning scan stored ring by ring in firing order, or None when the
    points do not go round in one direction (a solid-state or shuffled scan, a crop)."""
    if len(points) < 100:
        return None
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    covered = np.unique(np.floor((azimuth + np.pi) / (2 * np.pi) * 360).astype(int)).size / 360
    if covered < MIN_AZIMUTH_COVERAGE:
        return None
    step = _wrapped(np.diff(azimuth))
    small = np.abs(step) < np.radians(5.0)  # neighbours on one ring (a ring change jumps)
    if not small.any():
        return None
    direction = 1 if np.median(step[small]) > 0 else -1
    if np.mean(np.sign(step[small]) == direction) < MIN_ORDERED_SHARE:
        return None
    return SweepOrder(direction, float(azimuth[0]))


def sweep_point_times(points: np.ndarray, order: SweepOrder, period_s: float, stamp_fraction: float) -> np.ndarray:
    """Each point's time (s) relative to the scan stamp: the share of the turn from
    ``order.start_azimuth`` in ``order.direction``, times ``period_s``, minus where the stamp
    lies in the sweep (``stamp_fraction``, 0 = start, 1 = end)."""
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    share = np.mod(order.direction * (azimuth - order.start_azimuth), 2 * np.pi) / (2 * np.pi)
    return (share - stamp_fraction) * period_s
