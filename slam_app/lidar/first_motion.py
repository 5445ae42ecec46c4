"""The motion between a recording's first two scans, searched instead of assumed zero.

A backend's first registration starts from no motion; a recording that starts moving fast for
its scan rate (a car at 2 Hz: 3.5 m between kitti_hdl64_101's scans 0 and 5) lies beyond LOAM's
and GenZ-ICP's reach from there, and their ground rings hold them near zero: both then diverge
(tens of metres). Point-to-plane ICP of the second scan against the first, coarse to fine, finds
that motion (3.58 m against the reference's 3.55 m there; ground constrains only height, roll
and pitch, so the rings do not hold it).
"""

from __future__ import annotations

import numpy as np

from slam_app.lidar.plane_icp import align_to_map_planes
from slam_app.pointcloud import voxel_downsample

SCHEDULE_M = (6.0, 3.0, 1.5)  # correspondence distances, coarse to fine (the kernel a third of each)
ITERATIONS_PER_STAGE = 30


def first_scan_points(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """What ``first_motion`` needs of the first scan: its points at half the voxel."""
    return voxel_downsample(points, 0.5 * voxel_m)


def first_motion(first_points: np.ndarray, second: np.ndarray, voxel_m: float) -> np.ndarray:
    """``T_first_second``: the second scan's pose in the first's frame, from no motion."""
    source = voxel_downsample(second, voxel_m)
    T = np.eye(4)
    for distance in SCHEDULE_M:
        T = align_to_map_planes(source, first_points, T, max_distance=distance, kernel=distance / 3.0,
                                normal_radius=voxel_m, max_iterations=ITERATIONS_PER_STAGE)
    return T
