"""Deskewing with the IMU: each point of a sweep moved to the sweep's middle by the gyro's
rotation between the two times and a constant velocity (the lidar's, from the last registrations),
instead of the odometry's constant-velocity twist for the rotation too; the registered pose and
points are then carried back to the scan stamp. A car's yaw rate changes within a sweep, and a
handheld sensor's much more; the gyro sees that, a constant twist cannot.

Frames: points and the velocity in the lidar frame; the gyro in the IMU frame, conjugated into
the lidar's by ``R_lidar_imu`` (the lever arm's share of the motion, omega x r, is left out: a few
mm over a sweep at a car's yaw rate).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from slam_app.imu.preintegration import integrate_rotation
from slam_app.types import ImuBatch, LidarScan


@dataclass(frozen=True, eq=False)
class ImuDeskewed:
    """``scan``: the points moved to the sweep's middle (no times left); ``T_stamp_middle``:
    the lidar at the middle in its frame at the stamp (the gyro's rotation, the velocity's
    translation), to carry the registered pose and points back to the stamp."""

    scan: LidarScan
    T_stamp_middle: np.ndarray
    middle_s: float  # the middle's time after the stamp


def imu_deskewed(scan: LidarScan, imu: ImuBatch, R_lidar_imu: np.ndarray, v_lidar: np.ndarray,
                 gyro_bias: np.ndarray | None = None, clock_offset_s: float = 0.0) -> ImuDeskewed | None:
    """The scan with every point at time ``t`` (``scan.times``, relative to the stamp) moved to
    the sweep's middle ``m``: ``p_m = R_m_t p + v_lidar (t - m)`` in the frame at the stamp's
    axes, with the rotations from the gyro (less ``gyro_bias``; the IMU's clock
    ``clock_offset_s`` later) and ``v_lidar`` (m/s, lidar frame). To the middle, as LOAM and
    KISS-ICP deskew: a velocity error then stretches the scan about its middle instead of
    shifting it, so the registration does not feed it back into the next velocity. None when the
    scan has no times or the samples do not cover its sweep and stamp."""
    if scan.times is None or not len(scan.points):
        return None
    t_first, t_last = float(scan.times.min()), float(scan.times.max())
    middle = 0.5 * (t_first + t_last)
    stamp = scan.stamp + clock_offset_s  # on the IMU's clock
    base, top = stamp + min(t_first, 0.0), stamp + max(t_last, 0.0)  # the sweep and the stamp
    if not len(imu) or imu.stamps[0] > base or imu.stamps[-1] < top:
        return None
    # knots: the sweep's start and every sample inside it; between knots the rotation turns at
    # the rate of the sample held there (zero-order hold, as ``integrate_rotation``): the
    # rotation at each knot is the one before it times that piece's turn
    inside = imu.stamps[np.searchsorted(imu.stamps, stamp + t_first, side="right"):
                        np.searchsorted(imu.stamps, stamp + t_last, side="left")] - stamp
    knots = np.concatenate([[t_first], inside])
    held = np.maximum(np.searchsorted(imu.stamps, stamp + knots, side="right") - 1, 0)
    bias = np.zeros(3) if gyro_bias is None else np.asarray(gyro_bias, dtype=np.float64)
    rates_imu = imu.gyro[held] - bias  # rad/s, IMU frame
    if t_first >= 0.0:
        R_first = integrate_rotation(imu, stamp, stamp + t_first, gyro_bias)
    else:
        R_first = integrate_rotation(imu, stamp + t_first, stamp, gyro_bias).T
    turns = Rotation.from_rotvec(rates_imu[:-1] * np.diff(knots)[:, None]).as_matrix() if len(knots) > 1 else []
    R_knots = np.empty((len(knots), 3, 3))  # R_stamp_knot, IMU frame
    R_knots[0] = R_first
    for j, turn in enumerate(turns):
        R_knots[j + 1] = R_knots[j] @ turn
    R_knots = np.einsum("ij,njk,lk->nil", R_lidar_imu, R_knots, R_lidar_imu)  # lidar frame
    rates = rates_imu @ R_lidar_imu.T  # rad/s, lidar frame

    def rotated(times: np.ndarray, points: np.ndarray) -> np.ndarray:
        """``R_stamp_t p`` for each time and point: the knot's rotation, then the rest of the way."""
        piece = np.clip(np.searchsorted(knots, times, side="right") - 1, 0, len(knots) - 1)
        turned = _rodrigues(rates[piece] * (times - knots[piece])[:, None], points)
        return np.einsum("nij,nj->ni", R_knots[piece], turned)

    v = np.asarray(v_lidar, dtype=np.float64)
    at_stamp = rotated(scan.times, scan.points) + scan.times[:, None] * v[None]
    T_stamp_middle = np.eye(4)
    T_stamp_middle[:3, :3] = rotated(np.full(3, middle), np.eye(3)).T  # the columns: R applied to each axis
    T_stamp_middle[:3, 3] = v * middle
    at_middle = (at_stamp - T_stamp_middle[:3, 3]) @ T_stamp_middle[:3, :3]  # inv(T_stamp_middle) p
    return ImuDeskewed(replace(scan, points=at_middle, times=None), T_stamp_middle, middle)


def _rodrigues(rotation_vectors: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``Exp(theta_n) p_n`` for (N, 3) rotation vectors and points (Rodrigues' formula)."""
    angle = np.linalg.norm(rotation_vectors, axis=1)
    safe = np.where(angle > 1e-12, angle, 1.0)
    axis = rotation_vectors / safe[:, None]
    cos, sin = np.cos(angle)[:, None], np.sin(angle)[:, None]
    along = np.sum(axis * points, axis=1)[:, None] * axis
    return points * cos + np.cross(axis, points) * sin + along * (1.0 - cos)
