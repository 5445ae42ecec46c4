"""Scan Context (Kim & Kim, IROS 2018): a polar (ring x sector) grid of the maximum point
height around the sensor, compared under column shifts, which also give the relative yaw."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam_app.config import LoopConfig


@dataclass(frozen=True)
class ScanContextParams:
    rings: int = 20
    sectors: int = 60
    max_radius: float = 80.0  # m
    height_offset: float = 2.0  # m added to z so that the ground is positive (sensor ~2 m up)


def scan_context_params(loop: LoopConfig) -> ScanContextParams:
    """The descriptor settings of a ``LoopConfig``."""
    return ScanContextParams(loop.sc_rings, loop.sc_sectors, loop.sc_max_radius_m, loop.sc_height_offset_m)


def scan_context(points: np.ndarray, params: ScanContextParams) -> np.ndarray:
    """(rings, sectors) maximum of ``z + height_offset`` (>= 0) per bin; points in the lidar
    frame, z up. Sector 0 starts at azimuth -pi."""
    xy_range = np.hypot(points[:, 0], points[:, 1])
    keep = (xy_range < params.max_radius) & (xy_range > 0.1)
    azimuth = np.arctan2(points[keep, 1], points[keep, 0])
    ring = np.minimum((xy_range[keep] / params.max_radius * params.rings).astype(int), params.rings - 1)
    sector = np.minimum(((azimuth + np.pi) / (2 * np.pi) * params.sectors).astype(int), params.sectors - 1)
    height = np.maximum(points[keep, 2] + params.height_offset, 0.0)
    grid = np.zeros(params.rings * params.sectors)
    np.maximum.at(grid, ring * params.sectors + sector, height)
    return grid.reshape(params.rings, params.sectors)


def ring_key(descriptor: np.ndarray) -> np.ndarray:
    """Rotation-invariant summary: mean of each ring."""
    return descriptor.mean(axis=1)


def scan_context_distance(query: np.ndarray, candidate: np.ndarray, min_columns: int = 10) -> tuple[float, int]:
    """Smallest mean column cosine distance over all column shifts of ``candidate``, and that
    shift. Columns empty in either descriptor are left out; a shift with fewer than
    ``min_columns`` shared columns counts as distance 1 (no evidence)."""
    sectors = query.shape[1]
    columns = (np.arange(sectors)[None, :] - np.arange(sectors)[:, None]) % sectors  # roll by s, per row s
    shifted = candidate[:, columns].transpose(1, 0, 2)  # (S, rings, sectors)
    dots = np.einsum("rc,src->sc", query, shifted)
    norms = np.linalg.norm(query, axis=0)[None, :] * np.linalg.norm(shifted, axis=1)
    valid = norms > 0
    cosine = np.where(valid, dots / np.where(valid, norms, 1.0), 0.0)
    count = valid.sum(axis=1)
    similarity = np.where(count >= min_columns, cosine.sum(axis=1) / np.maximum(count, 1), 0.0)
    best = int(np.argmax(similarity))
    return float(1.0 - similarity[best]), best


def shift_to_yaw(shift: int, sectors: int) -> float:
    """Yaw (rad) of the rotation ``R_query_candidate`` that a best column shift stands for."""
    yaw = shift * 2.0 * np.pi / sectors
    return float((yaw + np.pi) % (2 * np.pi) - np.pi)
