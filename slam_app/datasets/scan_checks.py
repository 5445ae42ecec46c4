"""Turn a raw cloud into a checked :class:`~slam_app.types.LidarScan` (the data boundary)."""

from __future__ import annotations

import numpy as np

from slam_app.datasets.pointcloud_io import RawCloud, point_times_seconds
from slam_app.errors import ScanError
from slam_app.types import LidarScan


def make_scan(raw: RawCloud, index: int, stamp: float, source: str) -> LidarScan:
    """Check a raw cloud and build a scan: drops non-finite points, converts per-point
    times to seconds relative to ``stamp``. Raises ScanError for an empty or all-NaN scan."""
    points = np.asarray(raw.points, dtype=np.float64)  # no copy when already float64
    if points.ndim != 2 or points.shape[1] != 3:
        raise ScanError(source, f"points must be (N, 3), got {points.shape}")
    if points.shape[0] == 0:
        raise ScanError(source, "empty scan: 0 points")
    finite = np.isfinite(points).all(axis=1)
    times = None
    if raw.time_values is not None:
        times = point_times_seconds(raw.time_values, stamp)
        if times.shape[0] != points.shape[0]:
            raise ScanError(source, f"{times.shape[0]} point times for {points.shape[0]} points")
        finite &= np.isfinite(times)
    n_finite = int(finite.sum())
    if n_finite == 0:
        raise ScanError(source, f"all {points.shape[0]} points are NaN or inf")
    intensity = raw.intensity
    rings = raw.rings
    if rings is not None and rings.shape[0] != points.shape[0]:
        raise ScanError(source, f"{rings.shape[0]} ring values for {points.shape[0]} points")
    if n_finite < points.shape[0]:
        points = points[finite]
        intensity = None if intensity is None else np.asarray(intensity)[finite]
        times = None if times is None else times[finite]
        rings = None if rings is None else rings[finite]
    if (points[0] == points[-1]).all() and (points == points[0]).all():  # cheap unless first == last
        raise ScanError(source, f"all {points.shape[0]} points are the same point {points[0].tolist()}: not a scan")
    return LidarScan(index=index, stamp=float(stamp), points=points,
                     intensity=None if intensity is None else np.asarray(intensity, dtype=np.float64),
                     times=times, source=source, rings=rings)
