"""A mapped trajectory placed in the GPS frame: the rigid transform ``T_gps_world`` that best
carries the GPS antenna's track (the trajectory slerped onto each fix's stamp, the lever arm
applied) onto the fixes, fitted by Umeyama (SE3) again without the fixes whose residual exceeds
both the chi-square gate of ``sigma_m`` and 3x the median residual (an outlier, not the
trajectory's own drift), until the set stops changing. The fit does not change the trajectory;
the lidar graph's GPS factors (``gps_factors``) start from it and gate with it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from slam_app.evaluation import align_umeyama
from slam_app.trajectory import Trajectory
from slam_app.types import GpsFixes


@dataclass(frozen=True)
class Georeference:
    """``T_gps_world``; ``used`` / ``gated``: indices of the fixes inside the trajectory's span
    that the fit kept / rejected; ``residual_m``: each used fix's distance after the fit."""

    T_gps_world: np.ndarray
    used: np.ndarray
    gated: np.ndarray
    residual_m: np.ndarray

    def summary(self) -> dict:
        return {"fixes_used": int(self.used.size), "fixes_gated": int(self.gated.size),
                "residual_rms_m": float(np.sqrt(np.mean(self.residual_m**2))) if self.residual_m.size else None,
                "residual_max_m": float(self.residual_m.max()) if self.residual_m.size else None,
                "T_gps_world": self.T_gps_world.tolist()}


def georeference(trajectory: Trajectory, fixes: GpsFixes, p_body_antenna: np.ndarray, sigma_m: float = 0.3,
                 gate_probability: float = 0.9999, iterations: int = 10) -> Georeference:
    """Fit ``T_gps_world`` for ``trajectory`` (body poses in ``world``) from ``fixes``;
    ``p_body_antenna``: the antenna in the body frame (m). Needs three fixes inside the span
    that do not lie on one line."""
    inside = np.flatnonzero((fixes.stamps >= trajectory.stamps[0]) & (fixes.stamps <= trajectory.stamps[-1]))
    if inside.size < 3:
        raise ValueError(f"{inside.size} GPS fixes inside the trajectory's {trajectory.stamps[0]:.3f}-"
                         f"{trajectory.stamps[-1]:.3f} s: at least 3 are needed to georeference it")
    poses = trajectory.interpolated(fixes.stamps[inside]).poses
    antenna = poses[:, :3, :3] @ np.asarray(p_body_antenna, dtype=np.float64) + poses[:, :3, 3]
    return fit_antenna_track(antenna, fixes.positions[inside], inside, sigma_m, gate_probability, iterations)


def fit_antenna_track(antenna: np.ndarray, measured: np.ndarray, indices: np.ndarray, sigma_m: float = 0.3,
                      gate_probability: float = 0.9999, iterations: int = 10) -> Georeference:
    """:func:`georeference`'s fit from the antenna's positions in ``world`` (N, 3) at the fixes
    ``indices`` and those fixes' positions (N, 3)."""
    spread = np.linalg.svd(antenna - antenna.mean(axis=0), compute_uv=False)
    if spread[1] <= 1e-3 * spread[0]:  # (all at one point too: 0 <= 0)
        raise ValueError("the GPS fixes inside the trajectory lie on one line: the rotation about it is free")
    gate = np.sqrt(chi2.ppf(gate_probability, 3)) * sigma_m
    keep = np.ones(len(indices), dtype=bool)
    T = np.eye(4)
    for _ in range(iterations):
        T, _ = align_umeyama(antenna[keep], measured[keep])
        residual = np.linalg.norm(antenna @ T[:3, :3].T + T[:3, 3] - measured, axis=1)
        new_keep = residual <= max(gate, np.median(residual) * 3.0)
        if new_keep.sum() < 3 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    residual = np.linalg.norm(antenna @ T[:3, :3].T + T[:3, 3] - measured, axis=1)
    return Georeference(T, indices[keep], indices[~keep], residual[keep])
