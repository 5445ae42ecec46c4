"""Keyframe scans around one keyframe, in its lidar frame: what place descriptors and loop
verification compare."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def submap_points(T_world_lidar: Sequence[np.ndarray], scans: Sequence[np.ndarray], center: int, before: int,
                  after: int) -> np.ndarray:
    """The scans of keyframes ``center - before`` to ``center + after`` (those that exist), in
    the lidar frame of ``center``."""
    T_center_world = np.linalg.inv(T_world_lidar[center])
    parts = []
    for k in range(max(0, center - before), min(len(scans), center + after + 1)):
        T = T_center_world @ T_world_lidar[k]
        parts.append(scans[k] @ T[:3, :3].T + T[:3, 3])
    return np.vstack(parts)
