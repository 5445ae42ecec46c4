"""Scan preprocessing for registration: per-point time checks, voxel downsampling."""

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


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One point per voxel of ``voxel_size`` metres (KISS-ICP's C++ voxel filter)."""
    from kiss_icp.voxelization import voxel_down_sample

    if points.shape[0] == 0:
        return points
    return np.asarray(voxel_down_sample(np.ascontiguousarray(points, dtype=np.float64), voxel_size))
