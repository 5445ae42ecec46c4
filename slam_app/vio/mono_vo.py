"""Monocular visual odometry from feature tracks: two-view geometry per frame pair (essential
matrix, refined), the translation scale carried from pair to pair by the depths of the points
both pairs triangulate in their shared frame. Up to one global scale (the first step is 1)."""

from __future__ import annotations

import logging

import numpy as np

from slam_app.trajectory import Trajectory
from slam_app.vio.tracking import essential_ransac

log = logging.getLogger(__name__)


def mono_vo(observations: list[dict[int, tuple[float, float]]], stamps: np.ndarray, K: np.ndarray,
            threshold_px: float = 1.0, min_common: int = 8) -> Trajectory:
    """``T_world_cam`` per frame (world = first camera frame, the first step has unit length)."""
    poses = [np.eye(4)]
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
        ids = np.array(common)[pose.inliers]
        depth_unit = pose.points_a[:, 2]  # frame k-1, unit baseline
        if k > 1:
            ratios = [depth_in_previous[i] / d for i, d in zip(ids, depth_unit) if i in depth_in_previous and d > 0]
            if len(ratios) >= min_common:
                scale = float(np.median(ratios))
            else:
                log.warning("frame %d: %d points to carry the scale; keeping the previous one", k, len(ratios))
        T_b_a = np.eye(4)
        T_b_a[:3, :3] = pose.R_b_a
        T_b_a[:3, 3] = scale * pose.t_b_a
        poses.append(poses[-1] @ np.linalg.inv(T_b_a))
        points_b = (pose.points_a * scale) @ pose.R_b_a.T + scale * pose.t_b_a  # frame k, absolute
        depth_in_previous = {int(i): float(z) for i, z in zip(ids, points_b[:, 2]) if z > 0}
    return Trajectory(np.asarray(stamps, float)[:len(poses)], np.stack(poses))
