"""GPS position factors in the keyframe pose graph's final batch: each fix ties the antenna, at
the fix's stamp interpolated between the two keyframes around it, to the fix, through one more
variable, ``T_gps_world`` (the odometry world in the GPS frame), so that the graph and its
georeference are estimated together. Each factor has a Huber kernel; fixes the rigid fit of the
trajectory's antenna track rejects (:func:`georeference`'s chi-square and 3x-median gate) get none.

Error of a fix ``z`` at ``alpha`` between keyframes i and j (antenna ``a = R l + t`` of each,
``l`` its place in the lidar frame): ``e = R_G ((1 - alpha) a_i + alpha a_j) + t_G - z``.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import G, X

from slam_app.graph.georeference import georeference
from slam_app.trajectory import Trajectory
from slam_app.types import GpsFixes

T_GPS_WORLD = G(0)


@dataclass(frozen=True, eq=False)
class GpsLink:
    """The recording's fixes, the antenna in the lidar frame (m) and a fix's sigma (m)."""

    fixes: GpsFixes
    p_lidar_antenna: np.ndarray
    sigma_m: float


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _antenna(T: gtsam.Pose3, lever: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The antenna's position and its Jacobian in the pose's local coordinates (rotation, translation)."""
    R = T.rotation().matrix()
    return R @ lever + T.translation(), np.hstack([-R @ _skew(lever), R])


def interpolated_fix_factor(i: int, j: int, alpha: float, z: np.ndarray, lever: np.ndarray,
                            noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """The factor of one fix between keyframe nodes ``i`` and ``j`` (keys X(i), X(j), G(0))."""
    z = np.asarray(z, dtype=np.float64)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        a_i, J_i = _antenna(values.atPose3(this.keys()[0]), lever)
        a_j, J_j = _antenna(values.atPose3(this.keys()[1]), lever)
        T_G = values.atPose3(this.keys()[2])
        R_G = T_G.rotation().matrix()
        c = (1.0 - alpha) * a_i + alpha * a_j
        if H is not None:
            H[0] = (1.0 - alpha) * R_G @ J_i
            H[1] = alpha * R_G @ J_j
            H[2] = np.hstack([-R_G @ _skew(c), R_G])
        return R_G @ c + T_G.translation() - z

    return gtsam.CustomFactor(noise, [X(i), X(j), T_GPS_WORLD], error)


@dataclass(frozen=True)
class GpsFactors:
    """The factors, the initial ``T_gps_world`` (the rigid fit) and the fixes used / gated (indices)."""

    factors: list[gtsam.CustomFactor]
    T_gps_world: np.ndarray
    used: np.ndarray
    gated: np.ndarray


def gps_factors(stamps: np.ndarray, node_ids: list[int], T_world_lidar: np.ndarray, link: GpsLink,
                huber_k: float = 1.345) -> GpsFactors:
    """Factors for the fixes inside the keyframes' span (``stamps`` increasing, one per node,
    poses the current estimate). Raises ValueError when the fixes cannot place the trajectory
    (fewer than three inside, or all on one line)."""
    placed = georeference(Trajectory(stamps, T_world_lidar), link.fixes, link.p_lidar_antenna, link.sigma_m)
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_k),
                                           gtsam.noiseModel.Isotropic.Sigma(3, link.sigma_m))
    factors = []
    for f in placed.used:
        t = float(link.fixes.stamps[f])
        j = int(np.clip(np.searchsorted(stamps, t, side="right"), 1, len(stamps) - 1))
        i = j - 1
        alpha = float(np.clip((t - stamps[i]) / max(stamps[j] - stamps[i], 1e-9), 0.0, 1.0))
        factors.append(interpolated_fix_factor(node_ids[i], node_ids[j], alpha, link.fixes.positions[f],
                                               np.asarray(link.p_lidar_antenna, dtype=np.float64), noise))
    return GpsFactors(factors, placed.T_gps_world, placed.used, placed.gated)
