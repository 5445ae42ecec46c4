"""A registration measured against the last scan, for the self-check of a backend that reports
neither its matches nor its Hessian (KISS-ICP, GenZ-ICP: ``lidar/self_check.py``).

The registered source points are matched to their nearest neighbours in the last scan (its
map-resolution points, in the world frame): the share within ``distance`` of one is the inlier
share, and the point-to-plane Hessian over the points whose ``NEIGHBOURS`` nearest all lie that
close (the normal of that neighbourhood, from the closed-form 3x3 eigen-decomposition) gives the
worst-held direction of motion, per inlier: an inlier without such a neighbourhood adds nothing,
so thin support counts as weakly held (and fewer than three such points as not held at all).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from slam_app.lidar.first_motion import first_motion
from slam_app.lidar.loam.eigen3 import eigenvector, symmetric_eigenvalues
from slam_app.lidar.self_check import Registered, SelfCheck, weakest_translation
from slam_app.pointcloud import transformed

NEIGHBOURS = 5  # of each match in the last scan, for its normal


class LastScan:
    """The last kept scan: its points in its own lidar frame (``points``) and in the world
    (a k-d tree), and its pose."""

    def __init__(self, points: np.ndarray, T_world_lidar: np.ndarray) -> None:
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        self.T_world_lidar = np.array(T_world_lidar, dtype=np.float64)
        self.tree = cKDTree(transformed(self.points, self.T_world_lidar))

    def measure(self, source: np.ndarray, T_world_lidar: np.ndarray, distance: float) -> Registered:
        """``source`` (lidar frame) registered at ``T_world_lidar``, as the self-check sees it."""
        world = transformed(source, T_world_lidar)
        k = min(NEIGHBOURS, self.tree.n)
        gaps, neighbours = self.tree.query(world, k=k, distance_upper_bound=distance)
        gaps, neighbours = gaps.reshape(len(world), k), neighbours.reshape(len(world), k)
        matches = int(np.isfinite(gaps[:, 0]).sum())
        share = matches / max(len(world), 1)
        held = np.isfinite(gaps).all(axis=1)  # every neighbour near: a neighbourhood to take a normal from
        if held.sum() < 3:
            return Registered(np.array(T_world_lidar), share, 0.0)
        around = self.tree.data[neighbours[held]]  # (m, k, 3)
        centred = around - around.mean(axis=1, keepdims=True)
        covariance = np.einsum("mki,mkj->mij", centred, centred)
        normals = eigenvector(covariance, symmetric_eigenvalues(covariance)[:, 0])
        J = np.concatenate([np.cross(world[held], normals), normals], axis=1)  # rotation first
        return Registered(np.array(T_world_lidar), share, weakest_translation(J.T @ J, matches))


def checked_against_last_scan(check: SelfCheck, last: LastScan, source: np.ndarray, scan_points: np.ndarray,
                              T_found: np.ndarray, T_guess: np.ndarray, align: Callable[[np.ndarray], np.ndarray],
                              voxel: float) -> np.ndarray:
    """The self-check of a registration of ``source`` (the scan's registration points; all
    its map-resolution ones: ``scan_points``) that found ``T_found`` from the prediction
    ``T_guess``, measured against ``last`` (inliers within ``voxel``); ``align(T_start)`` runs
    the backend's registration from another start. Returns the pose kept; recorded at once."""

    def register_from(T_start: np.ndarray) -> Registered:
        return last.measure(source, align(T_start), voxel)

    def other_starts() -> dict[str, np.ndarray]:
        return {"no motion": last.T_world_lidar,
                "scan to scan": last.T_world_lidar @ first_motion(last.points, scan_points, voxel)}

    T_predicted_step = np.linalg.inv(last.T_world_lidar) @ T_guess
    kept = check.run(last.measure(source, T_found, voxel), T_guess, T_predicted_step, register_from, other_starts)
    check.commit()
    return kept.T_world_lidar
