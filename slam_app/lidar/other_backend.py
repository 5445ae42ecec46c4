"""The self-check's "other backend" start (``lidar/self_check.py``): a checked scan registered
by another backend's registration against the checked backend's own map points, put into that
backend's voxel map for the one call. KISS-ICP's point-to-point and GenZ-ICP's adaptive
point-to-plane slide in different places (GenZ-ICP was made for the degenerate structure where
point-to-point slides), so where one's basin missed the other's may hold. The result is only a
start: the checked backend registers again from it, on its own map. The voxel map is built
anew from the checked backend's whole local map on each checked scan: most of what a checked
scan costs beyond its extra registrations.
"""

from __future__ import annotations

import numpy as np
from kiss_icp.mapping import VoxelHashMap
from kiss_icp.registration import Registration

from slam_app.config import GenzConfig, KissConfig
from slam_app.lidar.genz_binding import genz, quiet_stdout, start_single_threaded, vectors

KISS_SOURCE_VOXEL = 1.5  # KISS-ICP registers a scan downsampled at this factor of its map voxel


def kiss_point_to_point(source: np.ndarray, map_points: np.ndarray, T_start: np.ndarray, config: KissConfig,
                        voxel: float, max_range: float, sigma: float) -> np.ndarray:
    """``source`` (N, 3) registered from ``T_start`` by KISS-ICP's point-to-point ICP (as
    ``config``, ``lidar.kiss``, sets it) against ``map_points`` (world frame) in a voxel map of
    ``voxel``; correspondences within 3 ``sigma``, its kernel ``sigma``, as KISS-ICP sets them."""
    voxel_map = VoxelHashMap(voxel, max_range, config.mapping.max_points_per_voxel)
    voxel_map.add_points(np.ascontiguousarray(map_points, dtype=np.float64))
    registration = Registration(config.registration.max_num_iterations, config.registration.convergence_criterion,
                                config.registration.max_num_threads)
    return np.asarray(registration.align_points_to_map(np.ascontiguousarray(source, dtype=np.float64), voxel_map,
                                                       T_start, 3.0 * sigma, sigma))


def genz_adaptive(source: np.ndarray, map_points: np.ndarray, T_start: np.ndarray, config: GenzConfig,
                  max_range: float, sigma: float) -> np.ndarray:
    """``source`` (N, 3) registered from ``T_start`` by GenZ-ICP's adaptive point-to-plane /
    point-to-point ICP against ``map_points`` (world frame) in its voxel map as ``config`` sets
    it; correspondences within 3 ``sigma``, its kernel ``sigma`` / 3, as GenZ-ICP sets them."""
    start_single_threaded()
    voxel_map = genz._VoxelHashMap(config.voxel_size, max_range, config.map_cleanup_radius,
                                   config.planarity_threshold, config.max_points_per_voxel)
    voxel_map._add_points(vectors(map_points))
    registration = genz._Registration(config.max_num_iterations, config.convergence_criterion, 1)
    with quiet_stdout():
        return np.asarray(registration._align_points_to_map(vectors(source), voxel_map, T_start, 3.0 * sigma,
                                                            sigma / 3.0))
