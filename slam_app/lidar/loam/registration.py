"""Scan-to-map registration of LOAM features: point-to-line residuals for edges, point-to-plane
for planar points, against a local feature map (k nearest neighbours, PCA line / plane fit),
robust (Cauchy) Gauss-Newton on SE(3).

Perturbation: ``T <- Exp(delta) T`` on the left (world frame), ``delta = [omega, v]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.spatial import cKDTree

from slam_app.config import LoamConfig
from slam_app.lidar.information import skew
from slam_app.lidar.loam.eigen3 import eigenvector, symmetric_eigenvalues
from slam_app.lidar.loam.features import Features
from slam_app.pointcloud import transformed, voxel_downsample


@dataclass(frozen=True, eq=False)
class Correspondences:
    """Per source point: a point on the map line / plane and its direction / normal."""

    source: np.ndarray  # (n, 3) lidar frame
    anchor: np.ndarray  # (n, 3) world
    axis: np.ndarray  # (n, 3) unit: line direction (edges) or plane normal (planes)


def neighbourhoods(tree: cKDTree, map_points: np.ndarray, query: np.ndarray, k: int, max_distance: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mask of queries with k neighbours within ``max_distance``, those neighbourhoods' means,
    covariances and ascending eigenvalues, and every query's k neighbour distances (inf beyond
    ``max_distance``)."""
    distance, index = tree.query(query, k=k, distance_upper_bound=max_distance, workers=-1)
    ok = np.isfinite(distance[:, -1])
    neighbours = map_points[index[ok]]  # (m, k, 3)
    mean = neighbours.mean(axis=1)
    centred = neighbours - mean[:, None, :]
    covariance = np.einsum("mki,mkj->mij", centred, centred) / k
    return ok, mean, covariance, symmetric_eigenvalues(covariance), distance


def _tree(points: np.ndarray, neighbours: int) -> cKDTree | None:
    """A k-d tree rebuilt with every scan: sliding-midpoint splits and no node compaction build
    in about half the time of scipy's defaults, for the same neighbours."""
    return cKDTree(points, balanced_tree=False, compact_nodes=False) if len(points) >= neighbours else None


class FeatureMap:
    """Edge and plane points in the world frame, voxel-downsampled, cropped to a radius."""

    def __init__(self, config: LoamConfig) -> None:
        self.config = config
        self.edges = np.empty((0, 3))
        self.planes = np.empty((0, 3))
        self._edge_tree: cKDTree | None = None
        self._plane_tree: cKDTree | None = None

    def __len__(self) -> int:
        return len(self.edges) + len(self.planes)

    def add(self, features: Features, T_world_lidar: np.ndarray) -> None:
        t = T_world_lidar[:3, 3]
        radius_sq = self.config.map_radius**2
        edges = np.vstack([self.edges, transformed(features.edges, T_world_lidar)])
        planes = np.vstack([self.planes, transformed(features.planes, T_world_lidar)])
        edges = edges[np.einsum("ij,ij->i", edges - t, edges - t) < radius_sq]
        planes = planes[np.einsum("ij,ij->i", planes - t, planes - t) < radius_sq]
        # the map keeps half the scan's feature spacing: more detail than one scan, bounded size
        self.edges = voxel_downsample(edges, self.config.edge_voxel / 2)
        self.planes = voxel_downsample(planes, self.config.plane_voxel / 2)
        self._edge_tree = _tree(self.edges, self.config.neighbours)
        self._plane_tree = _tree(self.planes, self.config.neighbours)

    def edge_correspondences(self, edges: np.ndarray, T: np.ndarray) -> Correspondences:
        """Edges against lines: neighbourhoods with one dominant direction (largest eigenvalue
        > 3x the middle one); the axis is that direction."""
        return self._correspond(edges, T, self._edge_tree, self.edges, "line")

    def plane_correspondences(self, planes: np.ndarray, T: np.ndarray) -> Correspondences:
        """Planar points against planes: thin neighbourhoods (smallest eigenvalue < 1 % of the
        sum); the axis is the normal."""
        return self._correspond(planes, T, self._plane_tree, self.planes, "plane")

    def _correspond(self, source: np.ndarray, T: np.ndarray, tree: cKDTree | None, map_points: np.ndarray,
                    shape: str) -> Correspondences:
        if tree is None or len(source) == 0:
            return Correspondences(np.empty((0, 3)), np.empty((0, 3)), np.empty((0, 3)))
        world = transformed(source, T)
        ok, mean, covariance, values, _ = neighbourhoods(tree, map_points, world, self.config.neighbours,
                                                         self.config.max_neighbour_distance)
        if shape == "line":
            good, which = values[:, 2] > 3.0 * values[:, 1], 2
        else:
            good, which = values[:, 0] < 0.01 * np.maximum(values.sum(axis=1), 1e-12), 0
        axis = eigenvector(covariance[good], values[good, which])
        return Correspondences(source[ok][good], mean[good], axis)


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """``T_world_lidar``; ``hessian`` (6x6, left world-frame perturbation, rotation first, robust
    weights, unscaled); residual RMSE (m) of the inliers (within 3 robust scales), the numbers of
    correspondences and of the residuals within one robust scale (``inliers``)."""

    T_world_lidar: np.ndarray
    hessian: np.ndarray
    rmse: float
    edge_matches: int
    plane_matches: int
    inliers: int

    @property
    def matches(self) -> int:
        return self.edge_matches + self.plane_matches


def _linear_system(edges: Correspondences, planes: Correspondences, T: np.ndarray, scale: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton H, g and the residual magnitudes (edges then planes)."""
    R, t = T[:3, :3], T[:3, 3]
    H, g = np.zeros((6, 6)), np.zeros(6)
    magnitudes = []
    if len(edges.source):
        p = edges.source @ R.T + t
        d = edges.axis
        projector = np.eye(3) - d[:, :, None] * d[:, None, :]  # (n, 3, 3)
        r = np.einsum("nij,nj->ni", projector, p - edges.anchor)  # (n, 3), distance to the line
        J = np.concatenate([np.einsum("nij,njk->nik", projector, -skew(p)), projector], axis=2)  # (n, 3, 6)
        e = np.linalg.norm(r, axis=1)
        w = 1.0 / (1.0 + (e / scale) ** 2)  # Cauchy
        H += np.einsum("n,nki,nkj->ij", w, J, J)
        g += np.einsum("n,nki,nk->i", w, J, r)
        magnitudes.append(e)
    if len(planes.source):
        p = planes.source @ R.T + t
        n = planes.axis
        r = np.einsum("ij,ij->i", n, p - planes.anchor)
        J = np.concatenate([np.cross(p, n), n], axis=1)  # (m, 6)
        w = 1.0 / (1.0 + (r / scale) ** 2)
        H += (J * w[:, None]).T @ J
        g += (J * w[:, None]).T @ r
        magnitudes.append(np.abs(r))
    return H, g, np.concatenate(magnitudes) if magnitudes else np.empty(0)


def register(features: Features, feature_map: FeatureMap, T_guess: np.ndarray, config: LoamConfig
             ) -> RegistrationResult:
    """Scan-to-map: ``outer_iterations`` associations, each followed by ``inner_iterations``
    robust Gauss-Newton steps on the fixed lines / planes."""
    T = T_guess.copy()
    H = np.zeros((6, 6))
    edges = planes = Correspondences(np.empty((0, 3)), np.empty((0, 3)), np.empty((0, 3)))
    for _ in range(config.outer_iterations):
        edges = feature_map.edge_correspondences(features.edges, T)
        planes = feature_map.plane_correspondences(features.planes, T)
        if len(edges.source) + len(planes.source) < 10:
            break
        settled = False  # the first step after a new association is tiny: nothing left to gain
        for step in range(config.inner_iterations):
            H, g, _ = _linear_system(edges, planes, T, config.robust_scale)
            try:
                delta = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
            except np.linalg.LinAlgError:
                settled = True
                break
            T = gtsam.Pose3.Expmap(delta).matrix() @ T
            if np.linalg.norm(delta[:3]) < 1e-5 and np.linalg.norm(delta[3:]) < 1e-4:
                settled = step == 0
                break
        if settled:
            break
    H, _, magnitudes = _linear_system(edges, planes, T, config.robust_scale)
    inliers = magnitudes[magnitudes < 3 * config.robust_scale]
    rmse = float(np.sqrt(np.mean(inliers**2))) if inliers.size else float("inf")
    return RegistrationResult(T, H, rmse, len(edges.source), len(planes.source),
                              int(np.count_nonzero(magnitudes < config.robust_scale)))
