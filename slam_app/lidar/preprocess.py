"""Scan preprocessing for registration: range checks, per-point time checks."""

from __future__ import annotations

import numpy as np

from slam_app.errors import ScanError
from slam_app.types import LidarScan


def check_point_times(scan: LidarScan) -> None:
    """Raise ScanError when per-point times cannot be used for deskewing (all equal:
    KISS-ICP would divide by zero and abort the process)."""
    if scan.times is None:
        return
    if scan.times.size and float(np.ptp(scan.times)) <= 0.0:
        raise ScanError(
            scan.source,
            f"all {scan.times.size} per-point times are equal ({scan.times[0]:.6g} s): cannot "
            "deskew; set lidar.deskew: false to map without deskewing",
        )



MIN_POINTS_IN_RANGE = 20


def check_points_in_range(scan: LidarScan, min_range: float, max_range: float) -> np.ndarray:
    """The mask of points between ``min_range`` and ``max_range`` m; raises ScanError when fewer
    than ``MIN_POINTS_IN_RANGE`` are."""
    squared = np.einsum("ij,ij->i", scan.points, scan.points)
    keep = (squared > min_range**2) & (squared < max_range**2)
    n_in_range = int(np.count_nonzero(keep))
    if n_in_range < MIN_POINTS_IN_RANGE:
        raise ScanError(scan.source, f"only {n_in_range} points between {min_range} and {max_range} m")
    return keep
