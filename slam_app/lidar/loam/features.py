"""LOAM feature extraction: ring assignment, curvature along each ring, edge (sharp) and planar
(flat) points with LOAM's rejection of occluded and near-parallel-beam points and per-sector
quotas; a kNN-neighbourhood variant for non-repetitive sensors (Livox) that have no rings.

Frames: everything here is in the lidar frame, metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter1d
from scipy.spatial import cKDTree

from slam_app.config import LoamConfig
from slam_app.pointcloud import elevation_deg, voxel_downsample

# (beams, lowest elevation deg, highest elevation deg) of uniformly spaced spinning lidars
UNIFORM_MODELS = {
    "hdl32": (32, -30.67, 10.67),
    "vlp16": (16, -15.0, 15.0),
    "vlp32": (32, -25.0, 15.0),
    "os1-64": (64, -16.6, 16.6),
    "os1-128": (128, -22.5, 22.5),
}


@dataclass(frozen=True, eq=False)
class Features:
    """Edge and planar feature points (lidar frame, m) of one scan."""

    edges: np.ndarray
    planes: np.ndarray


def hdl64_rings(elevation: np.ndarray) -> np.ndarray:
    """HDL-64E laser index from elevation (two blocks: 1/3 deg steps above -8.83 deg, 1/2 deg
    below; the same rule as A-LOAM), -1 outside the sensor's -24.9..+2 deg."""
    upper = np.rint((2.0 - elevation) * 3.0)
    lower = 32 + np.rint((-8.83 - elevation) * 2.0)
    rings = np.where(elevation >= -8.83, upper, lower).astype(np.int64)
    rings[(elevation > 2.5) | (elevation < -25.5) | (rings < 0) | (rings > 63)] = -1
    return rings


def uniform_rings(elevation: np.ndarray, beams: int, low: float, high: float) -> np.ndarray:
    step = (high - low) / (beams - 1)
    rings = np.rint((elevation - low) / step).astype(np.int64)
    rings[(rings < 0) | (rings >= beams)] = -1
    return rings


def nearest_rings(elevation: np.ndarray, ring_elevations_deg: list[float]) -> np.ndarray:
    """Ring per point: the nearest of the measured ring elevations (deg, low to high), -1 for a
    point more than half a ring spacing beyond the lowest or highest ring."""
    centres = np.asarray(ring_elevations_deg, np.float64)
    bounds = 0.5 * (centres[1:] + centres[:-1])
    rings = np.searchsorted(bounds, elevation).astype(np.int64)
    margin = 0.5 * float(np.median(np.diff(centres))) if len(centres) > 1 else 0.5
    rings[(elevation < centres[0] - margin) | (elevation > centres[-1] + margin)] = -1
    return rings


def resolve_sensor(config: LoamConfig, points: np.ndarray, rings: np.ndarray | None) -> str:
    """The sensor model to use: the configured one, or from the data (``auto``): the ring field,
    else the ring elevations of the sensor profile, else a fixed rule on the elevations."""
    if config.sensor != "auto":
        return config.sensor
    if rings is not None:
        return "ring-field"
    if config.ring_elevations_deg is not None:
        return "measured"
    elevation = elevation_deg(points)
    low, high = np.percentile(elevation, [0.5, 99.5])
    if low < -20.0 and high < 5.0:
        return "hdl64"
    return "livox"


def assign_rings(points: np.ndarray, sensor: str, rings: np.ndarray | None = None,
                 ring_elevations_deg: list[float] | None = None) -> np.ndarray | None:
    """Ring per point (-1 = unusable), or None for a non-repetitive sensor; ``measured`` takes
    the nearest of ``ring_elevations_deg``."""
    if sensor == "ring-field":
        return np.asarray(rings, np.int64)
    if sensor == "livox":
        return None
    elevation = elevation_deg(points)
    if sensor == "measured":
        if ring_elevations_deg is None:
            raise ValueError("the measured ring model needs lidar.loam.ring_elevations_deg")
        return nearest_rings(elevation, ring_elevations_deg)
    if sensor == "hdl64":
        return hdl64_rings(elevation)
    beams, low, high = UNIFORM_MODELS[sensor]
    return uniform_rings(elevation, beams, low, high)


def ring_curvature(points: np.ndarray, rings: np.ndarray, half_window: int, occlusion_ratio: float = 0.1
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points sorted by (ring, azimuth), their ring, LOAM curvature
    ``|sum_j (X_j - X_i)| / (2 w |X_i|)`` over the ``w`` neighbours each side, and a validity
    mask (window inside one ring, not occluded, not on a beam nearly parallel to the surface)."""
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    key = np.where(rings >= 0, rings + (azimuth + np.pi) / (2.0 * np.pi + 1e-6), np.inf)  # ring, then azimuth
    order = np.argsort(key, kind="stable")[:np.count_nonzero(rings >= 0)]  # the ringless (-1) sort last
    P, ring = points[order], rings[order]
    n, w = len(P), half_window
    if n < 2 * w + 1:
        return P, ring, np.zeros(n), np.zeros(n, bool)
    depth = np.sqrt(np.einsum("ij,ij->i", P, P))
    cumulative = np.cumsum(P, axis=0)
    # windows of 2w + 1 points centred on w .. n-w-1 (the others are invalid anyway)
    window_sum = cumulative[2 * w:].copy()
    window_sum[1:] -= cumulative[:-2 * w - 1]
    difference = window_sum - (2 * w + 1) * P[w:n - w]
    curvature = np.zeros(n)
    curvature[w:n - w] = np.sqrt(np.einsum("ij,ij->i", difference, difference)) / (
        2 * w * np.maximum(depth[w:n - w], 1e-6))
    valid = np.zeros(n, bool)
    valid[w:n - w] = (ring[:n - 2 * w] == ring[w:n - w]) & (ring[2 * w:] == ring[w:n - w])
    # occlusion: at a depth jump between neighbours the far side's w points are hidden edges
    gaps = np.diff(P, axis=0)
    step_sq = np.einsum("ij,ij->i", gaps, gaps)
    same_ring = ring[1:] == ring[:-1]
    jump = same_ring & (np.abs(np.diff(depth)) > occlusion_ratio * np.minimum(depth[:-1], depth[1:]))
    far_is_left = depth[:-1] > depth[1:]
    hidden = np.zeros(n + 1, np.int64)  # difference array for interval marking
    left = np.flatnonzero(jump & far_is_left)  # points left..left-w+1 hidden
    np.add.at(hidden, np.maximum(left - w + 1, 0), 1)
    np.add.at(hidden, left + 1, -1)
    right = np.flatnonzero(jump & ~far_is_left) + 1  # points right..right+w-1 hidden
    np.add.at(hidden, right, 1)
    np.add.at(hidden, np.minimum(right + w, n), -1)
    valid &= np.cumsum(hidden[:n]) == 0
    # near-parallel beam: both neighbours far compared with the range
    gap_sq = np.concatenate([[np.inf], step_sq, [np.inf]])
    parallel = (gap_sq[:-1] > 2e-4 * depth**2) & (gap_sq[1:] > 2e-4 * depth**2)
    valid &= ~parallel
    return P, ring, curvature, valid


def _top_per_group(groups: np.ndarray, score: np.ndarray, count: int) -> np.ndarray:
    """Indices of the ``count`` highest scores within each group."""
    if groups.size == 0:
        return groups
    order = np.lexsort((-score, groups))
    sorted_groups = groups[order]
    starts = np.flatnonzero(np.r_[True, sorted_groups[1:] != sorted_groups[:-1]])
    rank = np.arange(len(order)) - np.repeat(starts, np.diff(np.r_[starts, len(order)]))
    return order[rank < count]


def ring_features(points: np.ndarray, rings: np.ndarray, config: LoamConfig) -> Features:
    """Edges: per ring sector the ``edges_per_sector`` sharpest valid points above
    ``edge_threshold`` that are local curvature maxima (non-maximum suppression over the
    window). Planes: valid points below ``plane_threshold``, voxel-downsampled."""
    P, ring, curvature, valid = ring_curvature(points, rings, config.curvature_half_window, config.occlusion_ratio)
    if len(P) == 0:
        return Features(np.empty((0, 3)), np.empty((0, 3)))
    # sector of each point: equal shares of its ring's (azimuth-sorted) points
    starts = np.flatnonzero(np.r_[True, ring[1:] != ring[:-1]])
    lengths = np.diff(np.r_[starts, len(ring)])
    position = np.arange(len(ring)) - np.repeat(starts, lengths)
    sector = ring * config.sectors_per_ring + (position * config.sectors_per_ring) // np.repeat(lengths, lengths)
    masked = np.where(valid, curvature, -np.inf)
    local_max = masked >= maximum_filter1d(masked, size=2 * config.curvature_half_window + 1, mode="nearest")
    edge_candidates = np.flatnonzero(valid & local_max & (curvature > config.edge_threshold))
    chosen = edge_candidates[_top_per_group(sector[edge_candidates], curvature[edge_candidates],
                                            config.edges_per_sector)]
    edges = voxel_downsample(P[np.sort(chosen)], config.edge_voxel)
    planes = voxel_downsample(P[valid & (curvature < config.plane_threshold)], config.plane_voxel)
    return Features(edges, planes)


def knn_features(points: np.ndarray, config: LoamConfig, k: int = 10) -> Features:
    """Ringless sensors: PCA of each point's ``k`` nearest neighbours. Edges are linear
    neighbourhoods (largest eigenvalue > 3x the middle one, middle small), planes flat ones
    (smallest eigenvalue < 1 % of the sum, i.e. surface variation below 0.01)."""
    if len(points) < k + 1:
        return Features(np.empty((0, 3)), np.empty((0, 3)))
    tree = cKDTree(points)
    distance, index = tree.query(points, k=k)
    neighbours = points[index]  # (n, k, 3)
    centred = neighbours - neighbours.mean(axis=1, keepdims=True)
    covariance = np.einsum("nki,nkj->nij", centred, centred) / k
    eigenvalues = np.linalg.eigvalsh(covariance)  # ascending
    total = np.maximum(eigenvalues.sum(axis=1), 1e-12)
    compact = distance[:, -1] < config.max_neighbour_distance * 2
    linear = compact & (eigenvalues[:, 2] > 9.0 * eigenvalues[:, 1])
    flat = compact & ~linear & (eigenvalues[:, 0] / total < 0.01)
    return Features(voxel_downsample(points[linear], config.edge_voxel),
                    voxel_downsample(points[flat], config.plane_voxel))


def extract_features(points: np.ndarray, config: LoamConfig, rings: np.ndarray | None = None,
                     sensor: str | None = None) -> Features:
    """Edge and planar features of one scan (lidar frame)."""
    sensor = sensor or resolve_sensor(config, points, rings)
    ring_index = assign_rings(points, sensor, rings, config.ring_elevations_deg)
    if ring_index is None:
        return knn_features(points, config)
    return ring_features(points, ring_index, config)
