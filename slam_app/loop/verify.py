"""Geometric verification of a loop candidate: point-to-plane ICP (open3d), coarse to fine,
from the descriptor's yaw (or the current estimate) as the initial guess."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam_app.lidar.information import RegistrationQuality, registration_information
from slam_app.lidar.plane_icp import align_point_to_plane


@dataclass(frozen=True)
class VerifyParams:
    correspondence_schedule: tuple[float, ...] = (3.0, 1.5, 0.75)  # m, one ICP stage each
    min_fitness: float = 0.5  # inlier fraction at the last stage
    max_rmse: float = 0.3  # m, inlier RMSE at the last stage
    normal_radius: float = 1.5  # m
    max_iterations: int = 30
    effective_points: float = 100.0
    voxel_size: float = 0.4  # m, both submaps are downsampled to this before ICP


@dataclass(frozen=True)
class Verification:
    accepted: bool
    T_target_source: np.ndarray
    quality: RegistrationQuality
    reason: str


def verify_loop(source: np.ndarray, target: np.ndarray, T_init: np.ndarray, params: VerifyParams) -> Verification:
    """Register ``source`` (current keyframe's submap, its frame) to ``target`` (the old
    keyframe's submap, its frame) from ``T_init`` = initial ``T_target_source``."""
    from slam_app.pointcloud import voxel_downsample

    source = voxel_downsample(source, params.voxel_size)
    target = voxel_downsample(target, params.voxel_size)
    T = align_point_to_plane(source, target, T_init, distances=params.correspondence_schedule,
                             normal_radius=params.normal_radius, max_iterations=params.max_iterations)
    final = params.correspondence_schedule[-1]
    quality = registration_information(source, np.asarray(target), T, final, params.effective_points)
    if quality.fitness < params.min_fitness:
        return Verification(False, T, quality, f"fitness {quality.fitness:.2f} < {params.min_fitness}")
    if quality.inlier_rmse > params.max_rmse:
        return Verification(False, T, quality, f"inlier rmse {quality.inlier_rmse:.3f} m > {params.max_rmse} m")
    return Verification(True, T, quality, "ok")
