"""The IMU's first attitude and velocity in a GPS frame (local Cartesian, z up) from the first
fixes and the IMU: no still start, no assumption about which way the platform points.

Model (gtsam's preintegration, biases taken as zero over the window):
``p_k = p_0 + v_0 t_k + g t_k^2 / 2 + R_0 dp_k``, with ``dp_k`` the specific force integrated
twice from the first fix in the IMU's first frame (``deltaPij``), ``g = (0, 0, -9.81)``.
For a given ``R_0`` the model is linear in ``p_0, v_0``; removing each axis' constant and linear
part in ``t`` (the projection that eliminates them) leaves ``P(c) = R_0 P(dp)`` with
``c_k = p_k - g t_k^2 / 2``: a Kabsch problem, solved in closed form. The fit is robust to a bad
fix (Huber weights on each fix's position residual, reweighted). Its attitude covariance is
``sigma^2 H^-1`` with ``H = sum_k w_k (|q_k|^2 I - q_k q_k^T)``, ``q_k = R_0 P(dp)_k``: the
Gauss-Newton information of a small world-frame rotation of the fit, for fixes of noise ``sigma``."""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from slam_app.imu.preintegration import GRAVITY, preintegrate
from slam_app.types import GpsFixes, ImuBatch


@dataclass(frozen=True)
class GpsImuAlignment:
    """``R_world_imu`` and ``velocity`` (m/s) at the first fix; ``rms_m``: the fit's position
    residual;
    ``attitude_covariance``: (3, 3) rad^2 of a world-frame rotation error (``R_true = Exp(e) R``)
    for fixes of the noise given to the fit (infinite where it is not observable)."""

    R_world_imu: np.ndarray
    velocity: np.ndarray
    position: np.ndarray
    rms_m: float
    attitude_covariance: np.ndarray

    @property
    def attitude_sigma_rad(self) -> float:
        """The largest standard deviation of the attitude over any axis (inf: not observable)."""
        if not np.all(np.isfinite(self.attitude_covariance)):
            return float("inf")
        return float(np.sqrt(np.linalg.eigvalsh(self.attitude_covariance).max()))


def align_to_gps(fixes: GpsFixes, imu: ImuBatch, position_sigma_m: float = 0.3, huber_m: float = 0.5,
                 iterations: int = 10, lever_arm: np.ndarray | None = None) -> GpsImuAlignment:
    """Fit over all ``fixes`` (at least three; the IMU must cover them), each of noise
    ``position_sigma_m`` per axis, of an antenna at ``lever_arm`` in the IMU frame (the
    displacement becomes ``dp_k + dR_k lever``: the fitted position and velocity are the IMU's)."""
    if len(fixes) < 3:
        raise ValueError(f"the alignment needs at least 3 GPS fixes, got {len(fixes)}")
    tau = fixes.stamps - float(fixes.stamps[0])
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(GRAVITY)  # noise unused
    zero = gtsam.imuBias.ConstantBias()
    lever = np.zeros(3) if lever_arm is None else np.asarray(lever_arm, dtype=np.float64)
    dp = np.zeros((len(fixes), 3))
    dp[0] = lever
    pim = None
    for k in range(1, len(fixes)):
        pim = preintegrate(imu, fixes.stamps[k - 1], fixes.stamps[k], zero, params, into=pim)
        dp[k] = pim.deltaPij() + pim.deltaRij().matrix() @ lever
    gravity = np.array([0.0, 0.0, -GRAVITY])
    c = fixes.positions - 0.5 * tau[:, None] ** 2 * gravity
    basis = np.column_stack([np.ones_like(tau), tau])
    weights = np.ones(len(fixes))
    for _ in range(iterations):
        w = np.sqrt(weights)[:, None]
        cross = _detrended(c, basis, w).T @ _detrended(dp, basis, w)  # sum of P(c)_k P(dp)_k^T
        U, _, Vt = np.linalg.svd(cross)
        R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        linear = np.linalg.lstsq(basis * w, (c - dp @ R.T) * w, rcond=None)[0]  # rows: p_0, v_0
        residual = np.linalg.norm(c - dp @ R.T - basis @ linear, axis=1)
        weights = np.where(residual <= huber_m, 1.0, huber_m / np.maximum(residual, 1e-12))
    q = _detrended(dp, basis, np.sqrt(weights)[:, None]) @ R.T
    information = (q * q).sum() * np.eye(3) - q.T @ q
    eigenvalues = np.linalg.eigvalsh(information)
    if eigenvalues.min() > 1e-12 * max(eigenvalues.max(), 1e-300):
        covariance = position_sigma_m**2 * np.linalg.inv(information)
    else:  # a rotation about some axis leaves the fit unchanged
        covariance = np.diag([np.inf] * 3)
    return GpsImuAlignment(R, linear[1], linear[0], float(np.sqrt(np.mean(residual**2))), covariance)


def _detrended(values: np.ndarray, basis: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Each axis' weighted residual after its best fit in ``basis`` (constant + linear in t)."""
    coefficients = np.linalg.lstsq(basis * w, values * w, rcond=None)[0]
    return (values - basis @ coefficients) * w
