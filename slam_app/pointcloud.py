"""Operations on (N, 3) float64 point arrays shared by every subsystem."""

from __future__ import annotations

import numpy as np


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One point per voxel of ``voxel_size`` metres (KISS-ICP's C++ voxel filter)."""
    from kiss_icp.voxelization import voxel_down_sample

    if points.shape[0] == 0:
        return points
    return np.asarray(voxel_down_sample(np.ascontiguousarray(points, dtype=np.float64), voxel_size))


def as_stored(points: np.ndarray) -> np.ndarray:
    """``points`` rounded to float32 values, as float64: what a run's keyframe files hold, so a
    keyframe scan read back equals the one kept in memory."""
    return np.asarray(points, dtype=np.float32).astype(np.float64)


def transformed(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``points`` (N, 3) moved by the 4x4 transform ``T``: ``R p + t`` for each."""
    return np.asarray(points) @ T[:3, :3].T + T[:3, 3]


def elevation_deg(points: np.ndarray) -> np.ndarray:
    """Each point's elevation above the sensor's xy plane (deg)."""
    return np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
