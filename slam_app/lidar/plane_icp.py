"""Point-to-plane ICP of a scan against a point map, whose normals come from the map's own
neighbourhoods: open3d's for loop verification, and a deterministic one (numpy, scipy) for
KISS-ICP's young local map."""

from __future__ import annotations

import gtsam
import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

NORMAL_NEIGHBOURS = 30
MIN_PLANE_SPREAD = 0.05  # second over first principal variance of a neighbourhood with a plane


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def align_point_to_plane(source: np.ndarray, target: np.ndarray, T_guess: np.ndarray, *,
                         distances: tuple[float, ...], normal_radius: float, max_iterations: int,
                         kernel: float | None = None) -> np.ndarray:
    """``T_target_source`` from ``T_guess``: one ICP stage per correspondence distance in
    ``distances`` (coarse to fine), each minimising the point-to-plane distances of ``source``
    (N, 3) to ``target`` (M, 3), squared or, with ``kernel``, under Tukey's robust loss of that
    scale. The target's normals come from its points within ``normal_radius``."""
    target_cloud = _cloud(target)
    target_cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=NORMAL_NEIGHBOURS))
    source_cloud = _cloud(source)
    registration = o3d.pipelines.registration
    if kernel is None:
        estimation = registration.TransformationEstimationPointToPlane()
    else:
        estimation = registration.TransformationEstimationPointToPlane(registration.TukeyLoss(k=kernel))
    criteria = registration.ICPConvergenceCriteria(max_iteration=max_iterations)
    T = np.array(T_guess, dtype=np.float64)
    for distance in distances:
        T = np.asarray(registration.registration_icp(source_cloud, target_cloud, distance, T, estimation,
                                                     criteria).transformation).copy()
    return T


def _normals(target: np.ndarray, tree: cKDTree, indices: np.ndarray, radius: float) -> np.ndarray:
    """Unit normals (K, 3) of the plane through each ``target[indices]`` point's neighbours
    within ``radius`` (NaN where fewer than three, or where they lie along a line)."""
    distance, neighbour = tree.query(target[indices], k=NORMAL_NEIGHBOURS, distance_upper_bound=radius)
    valid = np.isfinite(distance)
    points = target[np.where(valid, neighbour, 0)]
    count = valid.sum(axis=1)
    weights = valid[:, :, None].astype(np.float64)
    mean = (points * weights).sum(axis=1) / np.maximum(count, 1)[:, None]
    centred = (points - mean[:, None, :]) * weights
    covariance = np.einsum("kni,knj->kij", centred, centred)
    values, vectors = np.linalg.eigh(covariance)
    normals = vectors[:, :, 0]
    # a plane needs spread in two directions: neighbours along one line (a ring on the ground
    # seen point by point) give no normal
    normals[(count < 3) | (values[:, 1] < MIN_PLANE_SPREAD * values[:, 2])] = np.nan
    return normals


MIN_CONSTRAINT_RATIO = 1e-3  # of the best-constrained direction's, rotation in metres at the scan's extent


def _constrained_step(H: np.ndarray, g: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The Gauss-Newton step ``-H^-1 g`` in the directions the planes constrain, zero in the
    others (flat ground alone leaves x, y and yaw free: the guess stays there). Rotation is
    weighed in metres at the points' RMS range, so that both kinds of direction compare."""
    extent = max(float(np.sqrt(np.mean(np.einsum("ij,ij->i", points, points)))), 1.0)
    D = np.r_[np.full(3, 1.0 / extent), np.ones(3)]  # tangent scaled: rotation * extent, translation
    values, vectors = np.linalg.eigh(H * np.outer(D, D))
    keep = values > MIN_CONSTRAINT_RATIO * values.max()
    basis = vectors[:, keep]
    return -D * (basis @ ((basis.T @ (D * g)) / values[keep]))


def align_to_map_planes(source: np.ndarray, map_points: np.ndarray, T_guess: np.ndarray, *,
                        max_distance: float, kernel: float, normal_radius: float, max_iterations: int,
                        tolerance: float = 1e-4) -> np.ndarray:
    """``T_map_source`` from ``T_guess`` by Gauss-Newton on the point-to-plane distances of
    ``source`` (N, 3) to its nearest ``map_points`` (M, 3) within ``max_distance``, under
    Tukey's robust loss of scale ``kernel``; each map point's normal is the plane through its
    neighbours within ``normal_radius``. Deterministic: the map is taken in sorted order (its
    order in memory does not matter), and no sum runs on threads (einsum, not BLAS)."""
    target = np.asarray(map_points, dtype=np.float64)
    target = target[np.lexsort(target.T[::-1])]
    tree = cKDTree(target)
    normals = np.full_like(target, np.nan)
    known = np.zeros(len(target), dtype=bool)
    T = np.array(T_guess, dtype=np.float64)
    for _ in range(max_iterations):
        moved = np.einsum("ij,nj->ni", T[:3, :3], source) + T[:3, 3]  # einsum: no threaded BLAS, same sums every run
        distance, nearest = tree.query(moved, distance_upper_bound=max_distance)
        found = np.isfinite(distance)
        moved, nearest = moved[found], nearest[found]
        new = np.unique(nearest[~known[nearest]])
        if new.size:
            normals[new] = _normals(target, tree, new, normal_radius)
            known[new] = True
        n = normals[nearest]
        planar = np.isfinite(n[:, 0])
        moved, n, q = moved[planar], n[planar], target[nearest[planar]]
        residual = np.einsum("ij,ij->i", n, moved - q)
        weight = np.where(np.abs(residual) < kernel, (1.0 - (residual / kernel) ** 2) ** 2, 0.0)
        if np.count_nonzero(weight) < 6:
            break
        J = np.hstack([np.cross(moved, n), n])  # d residual / d [rotation, translation], left perturbation
        H = np.einsum("ni,nj->ij", J * weight[:, None], J)
        xi = _constrained_step(H, np.einsum("ni,n->i", J, weight * residual), moved)
        T = gtsam.Pose3.Expmap(xi).matrix() @ T
        if np.linalg.norm(xi) < tolerance:
            break
    return T


YOUNG_MAP_ITERATIONS = 50


def align_to_young_map(source: np.ndarray, map_points: np.ndarray, T_guess: np.ndarray, sigma: float,
                       voxel_m: float) -> np.ndarray:
    """A scan against a local map of one or a few sweeps, point-to-plane (``lidar.kiss_start``):
    correspondences within 3 x the adaptive threshold ``sigma`` (at most 3 voxels), Tukey's kernel
    at ``sigma`` (at most a voxel), normals from neighbours within 2 voxels."""
    return align_to_map_planes(source, map_points, T_guess, max_distance=min(3.0 * sigma, 3.0 * voxel_m),
                               kernel=min(sigma, voxel_m), normal_radius=2.0 * voxel_m,
                               max_iterations=YOUNG_MAP_ITERATIONS)
