"""GPS position factors in the keyframe pose graph's final batch: each fix ties the antenna, at
the fix's stamp, to the fix through one more variable, ``T_gps_world`` (the odometry world in the
GPS frame), so that the graph and its georeference are estimated together. A fix between
keyframes is carried onto the keyframe before it by the lidar odometry between the two (the
per-scan poses: keyframes come by distance, so time says nothing about where a vehicle that
stopped is between them). Each factor has a Huber kernel; fixes the rigid fit of the antenna
track rejects (:func:`fit_antenna_track`'s chi-square and 3x-median gate) get none.

Error of a fix ``z`` tied to keyframe i, the antenna at ``l_i`` in that keyframe's frame (the
lever arm moved by the odometry from the keyframe to the fix's stamp):
``e = R_G (R_i l_i + t_i) + t_G - z``.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import G, X

from slam_app.graph.georeference import fit_antenna_track
from slam_app.trajectory import Trajectory
from slam_app.types import GpsFixes

T_GPS_WORLD = G(0)
HUBER_K = 1.345  # the fix factors' Huber kernel, in sigmas


@dataclass(frozen=True, eq=False)
class GpsLink:
    """The recording's fixes, the antenna in the lidar frame (m) and a fix's sigma (m)."""

    fixes: GpsFixes
    p_lidar_antenna: np.ndarray
    sigma_m: float


def fix_factor(i: int, z: np.ndarray, lever: np.ndarray, noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """The factor of one fix on keyframe node ``i`` (keys X(i), G(0)), the antenna at ``lever`` in
    that keyframe's lidar frame."""
    z = np.asarray(z, dtype=np.float64)
    lever = np.asarray(lever, dtype=np.float64)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        T_i = values.atPose3(this.keys()[0])
        T_G = values.atPose3(this.keys()[1])
        R_i, R_G = T_i.rotation().matrix(), T_G.rotation().matrix()
        antenna = R_i @ lever + T_i.translation()
        if H is not None:
            H[0] = R_G @ np.hstack([-R_i @ gtsam.SO3.Hat(lever), R_i])  # local coordinates: rotation, translation
            H[1] = np.hstack([-R_G @ gtsam.SO3.Hat(antenna), R_G])
        return R_G @ antenna + T_G.translation() - z

    return gtsam.CustomFactor(noise, [X(i), T_GPS_WORLD], error)


@dataclass(frozen=True)
class GpsFixFactor:
    """What one GPS factor says, for graph.json: the fix (GPS frame, m) ties the antenna, at
    ``antenna_in_node`` in keyframe ``node``'s lidar frame, through ``T_gps_world``."""

    node: int
    position_gps: np.ndarray
    antenna_in_node: np.ndarray


@dataclass(frozen=True)
class GpsFactors:
    """The factors (and ``fixes``, what each says), the initial ``T_gps_world`` (the rigid fit)
    and the fixes used / gated (indices)."""

    factors: list[gtsam.CustomFactor]
    T_gps_world: np.ndarray
    used: np.ndarray
    gated: np.ndarray
    fixes: list[GpsFixFactor]


def gps_factors(keyframe_stamps: np.ndarray, node_ids: list[int], T_odometry_keyframes: np.ndarray,
                T_estimate_keyframes: np.ndarray, odometry: Trajectory, link: GpsLink,
                huber_k: float = HUBER_K) -> GpsFactors:
    """Factors for the fixes inside the keyframes' span (``keyframe_stamps`` increasing, one per
    node; their odometry poses and their current estimates, ``T_world_lidar``), each on the
    keyframe before it, carried there by ``odometry`` (every scan's odometry pose). Raises
    ValueError when the fixes cannot place the trajectory (fewer than three inside, or all on one
    line)."""
    fixes = link.fixes
    first, last = max(keyframe_stamps[0], odometry.stamps[0]), min(keyframe_stamps[-1], odometry.stamps[-1])
    inside = np.flatnonzero((fixes.stamps >= first) & (fixes.stamps <= last))
    if inside.size < 3:
        raise ValueError(f"{inside.size} GPS fixes inside the keyframes' {first:.3f}-{last:.3f} s: at least 3 are "
                         f"needed to place them")
    stamps = fixes.stamps[inside]
    keyframe = np.clip(np.searchsorted(keyframe_stamps, stamps, side="right") - 1, 0, len(keyframe_stamps) - 1)
    T_keyframe_fix = np.linalg.inv(T_odometry_keyframes[keyframe]) @ odometry.interpolated(stamps).poses
    levers = T_keyframe_fix[:, :3, :3] @ np.asarray(link.p_lidar_antenna, dtype=np.float64) + T_keyframe_fix[:, :3, 3]
    estimate = T_estimate_keyframes[keyframe]
    antenna = np.einsum("nij,nj->ni", estimate[:, :3, :3], levers) + estimate[:, :3, 3]
    placed = fit_antenna_track(antenna, fixes.positions[inside], inside, link.sigma_m)
    noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_k),
                                           gtsam.noiseModel.Isotropic.Sigma(3, link.sigma_m))
    kept = [GpsFixFactor(node_ids[keyframe[n]], fixes.positions[inside[n]], levers[n])
            for n in np.searchsorted(inside, placed.used)]
    factors = [fix_factor(fix.node, fix.position_gps, fix.antenna_in_node, noise) for fix in kept]
    return GpsFactors(factors, placed.T_gps_world, placed.used, placed.gated, kept)
