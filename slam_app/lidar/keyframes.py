"""Keyframe decision by travelled distance and rotation since the last keyframe."""

from __future__ import annotations

import numpy as np


def rotation_angle_deg(R: np.ndarray) -> float:
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


class KeyframeSelector:
    """The first pose is a keyframe; later ones once the motion from the last keyframe
    exceeds ``distance_m`` metres or ``angle_deg`` degrees."""

    def __init__(self, distance_m: float, angle_deg: float) -> None:
        self.distance_m = distance_m
        self.angle_deg = angle_deg
        self._T_world_last: np.ndarray | None = None

    def is_keyframe(self, T_world_lidar: np.ndarray, every_scan: bool = False) -> bool:
        """Whether this pose is a keyframe; ``every_scan``: it is (the odometry's motion is not
        to be trusted to space them)."""
        if self._T_world_last is None or every_scan:
            self._T_world_last = T_world_lidar.copy()
            return True
        T_last_current = np.linalg.inv(self._T_world_last) @ T_world_lidar
        moved = np.linalg.norm(T_last_current[:3, 3]) >= self.distance_m
        turned = rotation_angle_deg(T_last_current[:3, :3]) >= self.angle_deg
        if moved or turned:
            self._T_world_last = T_world_lidar.copy()
            return True
        return False
