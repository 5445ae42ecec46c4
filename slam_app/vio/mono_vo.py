"""Monocular visual odometry from feature tracks: two-view geometry per frame pair (essential
matrix, refined), the translation scale carried from pair to pair by the depths of the points
both pairs triangulate in their shared frame. Up to one global scale (the first step is 1);
``mono_vo_ground`` also gives, per pair, the camera's height above the ground plane in the VO's
units (``slam_app.vio.ground_scale``), from which a known camera height gives metres."""

from __future__ import annotations

import logging

import numpy as np

from slam_app.trajectory import Trajectory
from slam_app.vio.ground_scale import ground_height
from slam_app.vio.tracking import essential_ransac

log = logging.getLogger(__name__)


def mono_vo(observations: list[dict[int, tuple[float, float]]], stamps: np.ndarray, K: np.ndarray,
            threshold_px: float = 1.0, min_common: int = 8) -> Trajectory:
    """``T_world_cam`` per frame (world = first camera frame, the first step has unit length)."""
    return _mono_vo(observations, stamps, K, threshold_px, min_common, None)[0]


def mono_vo_ground(observations: list[dict[int, tuple[float, float]]], stamps: np.ndarray, K: np.ndarray,
                   threshold_px: float = 1.0, min_common: int = 8, seed: int = 0) -> tuple[Trajectory, np.ndarray]:
    """``mono_vo``'s trajectory and, per frame pair (k-1, k), the height of camera k-1 above the
    ground plane its triangulated points hold, in the trajectory's units (NaN: no plane)."""
    return _mono_vo(observations, stamps, K, threshold_px, min_common, seed)


def _mono_vo(observations, stamps, K, threshold_px: float, min_common: int, ground_seed: int | None
             ) -> tuple[Trajectory, np.ndarray]:
    """The VO; with ``ground_seed``, also each pair's ground height (else all NaN)."""
    poses = [np.eye(4)]
    heights = np.full(max(len(observations) - 1, 0), np.nan)
    scale = 1.0
    depth_in_previous: dict[int, float] = {}  # this pair's points, depth in its first frame, absolute units
    for k in range(1, len(observations)):
        a, b = observations[k - 1], observations[k]
        common = [i for i in b if i in a]
        pose = essential_ransac(np.array([a[i] for i in common]).reshape(-1, 2),
                                np.array([b[i] for i in common]).reshape(-1, 2), K, threshold_px, seed=k) \
            if len(common) >= 8 else None
        if pose is None:
            log.warning("frame %d: no two-view geometry (%d common tracks); constant motion", k, len(common))
            step = np.linalg.inv(poses[-2]) @ poses[-1] if len(poses) > 1 else np.eye(4)
            poses.append(poses[-1] @ step)
            depth_in_previous = {}
            continue
        height_unit = None if ground_seed is None else \
            ground_height(pose.points_a, np.random.default_rng(ground_seed + k))  # unit baseline
        ids = np.array(common)[pose.inliers]
        depth_unit = pose.points_a[:, 2]  # frame k-1, unit baseline
        if k > 1:
            ratios = [depth_in_previous[i] / d for i, d in zip(ids, depth_unit) if i in depth_in_previous and d > 0]
            if len(ratios) >= min_common:
                scale = float(np.median(ratios))
            else:
                log.warning("frame %d: %d points to carry the scale; keeping the previous one", k, len(ratios))
        if height_unit is not None:  # in the trajectory's units: this pair's scale
            heights[k - 1] = height_unit * scale
        T_b_a = np.eye(4)
        T_b_a[:3, :3] = pose.R_b_a
        T_b_a[:3, 3] = scale * pose.t_b_a
        poses.append(poses[-1] @ np.linalg.inv(T_b_a))
        points_b = (pose.points_a * scale) @ pose.R_b_a.T + scale * pose.t_b_a  # frame k, absolute
        depth_in_previous = {int(i): float(z) for i, z in zip(ids, points_b[:, 2]) if z > 0}
    return Trajectory(np.asarray(stamps, float)[:len(poses)], np.stack(poses)), heights
