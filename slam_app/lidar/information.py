"""Information (inverse covariance) of a registration from its point-to-point Gauss-Newton
Hessian at convergence."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class RegistrationQuality:
    """``information`` (6x6, rotation first, in the tangent space of ``T_target_source`` on
    the right, as gtsam's BetweenFactorPose3 expects), inlier fraction and inlier RMSE (m)."""

    information: np.ndarray
    fitness: float
    inlier_rmse: float
    inliers: int


def skew(v: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3) cross-product matrices."""
    out = np.zeros((v.shape[0], 3, 3))
    out[:, 0, 1], out[:, 0, 2] = -v[:, 2], v[:, 1]
    out[:, 1, 0], out[:, 1, 2] = v[:, 2], -v[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -v[:, 1], v[:, 0]
    return out


def nearest_distances(source: np.ndarray, target: np.ndarray | cKDTree, T_target_source: np.ndarray,
                     max_correspondence: float, max_points: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """A regular subsample of ``source`` (at most ``max_points``: the statistics keep their
    shape) and each point's distance to its nearest target point once moved (inf beyond
    ``max_correspondence``)."""
    if len(source) > max_points:
        source = source[:: int(np.ceil(len(source) / max_points))]
    tree = target if isinstance(target, cKDTree) else cKDTree(target)
    moved = source @ T_target_source[:3, :3].T + T_target_source[:3, 3]
    distances, _ = tree.query(moved, distance_upper_bound=max_correspondence)
    return source, distances


def registration_information(
    source: np.ndarray,
    target: np.ndarray | cKDTree,
    T_target_source: np.ndarray,
    max_correspondence: float,
    effective_points: float = 100.0,
    min_sigma: float = 0.05,
    max_points: int = 4000,
) -> RegistrationQuality:
    """Hessian ``H = sum J^T J`` with ``J = [-[p]x, I]`` for every source point p (source
    frame) whose transformed position has a target neighbour within ``max_correspondence``.

    Scaled as ``H / N * effective_points / sigma^2`` with sigma the inlier RMSE (at least
    ``min_sigma``): the shape (degenerate directions) comes from the geometry, the scale from
    the residuals, and neighbouring points are not counted as independent measurements.
    """
    # the Hessian is normalised by N: a regular subsample keeps its shape
    source, distances = nearest_distances(source, target, T_target_source, max_correspondence, max_points)
    inlier = np.isfinite(distances)
    n = int(inlier.sum())
    if n < 6:
        return RegistrationQuality(np.eye(6) * 1e-6, n / max(len(source), 1), float("inf"), n)
    p = source[inlier]
    J = np.concatenate([-skew(p), np.broadcast_to(np.eye(3), (n, 3, 3))], axis=2)  # (n, 3, 6)
    H = np.einsum("nki,nkj->ij", J, J)
    rmse = float(np.sqrt(np.mean(distances[inlier] ** 2)))
    sigma = max(rmse, min_sigma)
    information = H / n * effective_points / sigma**2
    return RegistrationQuality(0.5 * (information + information.T), n / len(source), rmse, n)


def with_direction_scaled(information: np.ndarray, direction: np.ndarray, share: float) -> np.ndarray:
    """``information`` (6x6, rotation first) keeping ``share`` of what it says about a motion
    along the translation ``direction`` (3, in its tangent's frame) and all it says about the
    motions it weighs independently of that one (``v`` with ``v^T I e = 0``):
    ``I - (1 - share) I e e^T I / (e^T I e)``. The coupling goes with it: an error along the
    direction then pulls no rotation with it (scaling the translation alone would, where the
    points are not centred on the sensor)."""
    e = np.zeros(6)
    e[3:] = direction / np.linalg.norm(direction)
    along = information @ e
    scaled = information - (1.0 - share) * np.outer(along, along) / float(e @ along)
    return 0.5 * (scaled + scaled.T)


def with_translation_along(T_a_b: np.ndarray, T_a_b_other: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """``T_a_b`` (4x4) with its translation along ``direction`` (3, frame a) taken from
    ``T_a_b_other``; its rotation and its translation across the direction stay."""
    d = direction / np.linalg.norm(direction)
    out = np.array(T_a_b, dtype=np.float64)
    out[:3, 3] += float(np.dot(T_a_b_other[:3, 3] - T_a_b[:3, 3], d)) * d
    return out
