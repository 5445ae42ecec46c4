"""Metric scale for monocular VO from a known camera height above the ground, as the AFIT
comparison does on KITTI (the camera is 1.65 m above the road): per frame pair, the points the
pair triangulates below the optical axis, the dominant plane among them (RANSAC, its normal near
the camera's down axis), the camera centre's distance to it in the VO's units; the scale is the
known height over the most common of those distances (the peak of their density, in log space)
rather than their median.

The peak was chosen on KITTI 07 (bench/vo_frontends.py), where the median height is about 15 %
short (the scale from it 17 % long); the one other drive here has too few pairs with a plane to
check it. One scale for the whole run: where the VO's own scale jumps (too few points to carry
it, a frame without two-view geometry), the heights on either side disagree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam_app.trajectory import Trajectory


@dataclass(frozen=True)
class GroundScale:
    scale: float  # metres per VO unit: the known height over the heights' peak
    median_scale: float  # the same from their median (for comparison)
    frames_with_ground: int  # frame pairs whose points held a ground plane
    frame_pairs: int
    height_iqr_over_peak: float  # interquartile range of the heights over their peak (unitless)


def ground_height(points_cam: np.ndarray, rng: np.random.Generator, below_horizon: float = 0.1,
                  max_tilt_deg: float = 15.0, inlier_fraction_of_depth: float = 0.02, iterations: int = 200,
                  min_inliers: int = 15) -> float | None:
    """Distance from the camera centre to the ground plane among ``points_cam`` (camera frame:
    x right, y down, z forward; any consistent unit), or None. Ground candidates are in front of
    the camera and at least ``below_horizon`` (y / z) below the optical axis; the plane's normal
    must be within ``max_tilt_deg`` of the y axis; a point is on it within
    ``inlier_fraction_of_depth`` of the candidates' median depth."""
    points = np.asarray(points_cam, float)
    points = points[(points[:, 2] > 0) & (points[:, 1] > below_horizon * points[:, 2])]
    if len(points) < min_inliers:
        return None
    threshold = inlier_fraction_of_depth * float(np.median(points[:, 2]))
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    # every iteration's three points at once (distinct within each sample)
    samples = points[np.argsort(rng.random((iterations, len(points))), axis=1)[:, :3]]  # (iterations, 3, 3)
    normals = np.cross(samples[:, 1] - samples[:, 0], samples[:, 2] - samples[:, 0])
    lengths = np.linalg.norm(normals, axis=1)
    level = (lengths > 0) & (np.abs(normals[:, 1]) >= cos_tilt * lengths)
    if not level.any():
        return None
    normals = normals[level] / lengths[level, None]
    distances = np.abs(points @ normals.T - np.einsum("ij,ij->i", samples[level, 0], normals))  # (n, planes)
    counts = (distances < threshold).sum(axis=0)
    best = distances[:, int(np.argmax(counts))] < threshold  # the first of the most supported
    if best.sum() < min_inliers:
        return None
    on_plane = points[best]
    centroid = on_plane.mean(axis=0)
    normal = np.linalg.svd(on_plane - centroid)[2][-1]  # least-squares plane through the inliers
    if abs(normal[1]) < cos_tilt:
        return None
    return float(abs(normal @ centroid))


def scale_from_heights(heights: np.ndarray, camera_height_m: float, bandwidth: float = 0.05,
                       min_pairs: int = 10, min_fraction: float = 0.2) -> GroundScale:
    """The scale from per-pair heights (NaN where a pair had no plane): the known height over
    the peak of the heights' density (Gaussian kernel of ``bandwidth`` in log height, i.e. 5 %).
    ValueError when fewer than ``min_pairs`` pairs, or ``min_fraction`` of them, held a plane."""
    heights = np.asarray(heights, float)
    valid = heights[np.isfinite(heights) & (heights > 0)]
    if valid.size < max(min_pairs, min_fraction * heights.size):
        raise ValueError(f"{valid.size} of {heights.size} frame pairs held a ground plane below the optical axis "
                         f"(at least {max(min_pairs, int(np.ceil(min_fraction * heights.size)))} are needed): "
                         f"no scale from the camera height")
    log_heights = np.log(valid)
    grid = np.linspace(log_heights.min(), log_heights.max(), 2000)
    density = np.concatenate([np.exp(-0.5 * ((part[:, None] - log_heights[None, :]) / bandwidth) ** 2).sum(axis=1)
                              for part in np.array_split(grid, 20)])  # 100 grid points at a time
    peak = float(np.exp(grid[int(np.argmax(density))]))
    q1, q3 = np.percentile(valid, [25, 75])
    return GroundScale(camera_height_m / peak, camera_height_m / float(np.median(valid)), int(valid.size),
                       len(heights), float((q3 - q1) / peak))


def scaled(trajectory: Trajectory, scale: float) -> Trajectory:
    """The trajectory scaled about its first pose: each pose's motion from the first pose has its
    translation times ``scale``; the first pose stays where it is."""
    T_first = np.linalg.inv(trajectory.poses[0])
    poses = np.einsum("ij,njk->nik", T_first, trajectory.poses)
    poses[:, :3, 3] *= scale
    return Trajectory(trajectory.stamps, np.einsum("ij,njk->nik", trajectory.poses[0], poses))
