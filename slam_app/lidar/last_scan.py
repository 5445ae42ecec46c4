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
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from slam_app.lidar.loam.eigen3 import eigenvector
from slam_app.lidar.loam.registration import neighbourhoods
from slam_app.lidar.self_check import Registered, SelfCheck, other_starts, translation_hold, weakest_translation
from slam_app.pointcloud import transformed

NEIGHBOURS = 5  # of each match in the last scan, for its normal


class LastScan:
    """The last kept scan: its points in its own lidar frame (``points``) and in the world
    (a k-d tree, built when first measured against: young-map scans are not checked), and its
    pose."""

    def __init__(self, points: np.ndarray, T_world_lidar: np.ndarray) -> None:
        self.points = np.array(points, dtype=np.float64)  # its own: the tree is built later
        self.T_world_lidar = np.array(T_world_lidar, dtype=np.float64)

    @cached_property
    def tree(self) -> cKDTree:
        return cKDTree(transformed(self.points, self.T_world_lidar))

    def measure(self, source: np.ndarray, T_world_lidar: np.ndarray, distance: float) -> Registered:
        """``source`` (lidar frame) registered at ``T_world_lidar``, as the self-check sees it."""
        matches, hessian = self._point_to_plane(source, T_world_lidar, distance)
        share = matches / max(len(source), 1)
        weakest = 0.0 if hessian is None else weakest_translation(hessian, matches)
        return Registered(np.array(T_world_lidar), share, weakest)

    def hold(self, source: np.ndarray, T_world_lidar: np.ndarray, distance: float) -> tuple[float, np.ndarray | None]:
        """How well the registration holds its worst-held direction of translation (per match,
        ``weakest_translation``) and that direction in the world frame (None: nothing held)."""
        matches, hessian = self._point_to_plane(source, T_world_lidar, distance)
        return (0.0, None) if hessian is None else translation_hold(hessian, matches)

    def _point_to_plane(self, source: np.ndarray, T_world_lidar: np.ndarray, distance: float
                        ) -> tuple[int, np.ndarray | None]:
        """The matches within ``distance`` and the point-to-plane Hessian (rotation first, world
        frame) over the held ones; None with fewer than three held."""
        world = transformed(source, T_world_lidar)
        held, _, covariance, values, gaps = neighbourhoods(self.tree, self.tree.data, world, NEIGHBOURS, distance)
        matches = int(np.isfinite(gaps[:, 0]).sum())
        if held.sum() < 3:  # held: every neighbour near, a neighbourhood to take a normal from
            return matches, None
        normals = eigenvector(covariance, values[:, 0])
        J = np.concatenate([np.cross(world[held], normals), normals], axis=1)  # rotation first
        return matches, J.T @ J


def checked_against_last_scan(check: SelfCheck, last: LastScan, source: np.ndarray, scan_points: np.ndarray,
                              T_found: np.ndarray, T_guess: np.ndarray, align: Callable[[np.ndarray], np.ndarray],
                              backend_starts: dict[str, Callable[[], np.ndarray]], voxel: float) -> np.ndarray:
    """The self-check of a registration of ``source`` (the scan's registration points; all
    its map-resolution ones: ``scan_points``) that found ``T_found`` from the prediction
    ``T_guess``, measured against ``last`` (inliers within ``voxel``); ``align(T_start)`` runs
    the backend's registration from another start; ``backend_starts`` are the backend's own
    (``self_check.other_starts``). Returns the pose kept; recorded at once."""

    def register_from(T_start: np.ndarray) -> Registered:
        return last.measure(source, align(T_start), voxel)

    T_predicted_step = np.linalg.inv(last.T_world_lidar) @ T_guess
    kept = check.run(last.measure(source, T_found, voxel), T_guess, T_predicted_step, register_from,
                     other_starts(last.T_world_lidar, lambda: last.points, scan_points, voxel, backend_starts))
    check.commit()
    return kept.T_world_lidar
