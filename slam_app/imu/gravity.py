"""Gravity direction and the first velocity in an odometry world (not gravity-aligned) from
keyframe positions and the IMU's specific force."""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from slam_app.imu.preintegration import GRAVITY, preintegrate
from slam_app.types import ImuBatch


@dataclass(frozen=True)
class GravityFit:
    """``gravity`` (m/s^2, odometry world, |g| = 9.81) and the IMU's ``velocity`` (m/s, same
    world) at the window's first keyframe."""

    gravity: np.ndarray
    velocity: np.ndarray


def gravity_from_positions(stamps: np.ndarray, T_world_imu: np.ndarray, imu: ImuBatch,
                           huber_m: float = 0.05, iterations: int = 10) -> GravityFit:
    """Gravity and the first velocity from keyframe IMU positions over a window.

    Model: ``p_k = p_0 + v_0 t_k + g t_k^2 / 2 + S_k`` with ``S_k`` the specific force double
    integrated in the world (attitude: the first keyframe's odometry rotation, then the gyro;
    biases taken as zero). ``p_0, v_0, g`` by Huber-weighted least squares (``huber_m`` on each
    keyframe's position residual), so that one bad registration in the window (a start-up
    transient, say) does not tilt gravity; velocities from two odometry poses would take it in full.
    The velocity ``v_0`` comes out of the same fit, as robust to that transient.
    """
    tau = stamps - float(stamps[0])
    # S_k = R_world_imu0 @ (specific force preintegrated from the first keyframe, zero bias)
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(GRAVITY)  # gravity and noise unused
    zero = gtsam.imuBias.ConstantBias()
    S = np.zeros((len(stamps), 3))
    pim = None
    for k in range(1, len(stamps)):
        pim = preintegrate(imu, stamps[k - 1], stamps[k], zero, params, into=pim)
        S[k] = T_world_imu[0, :3, :3] @ pim.deltaPij()
    A = np.zeros((3 * len(stamps), 9))
    for k, tk in enumerate(tau):
        A[3 * k:3 * k + 3] = np.hstack([np.eye(3), tk * np.eye(3), 0.5 * tk * tk * np.eye(3)])
    b = (T_world_imu[:, :3, 3] - S).reshape(-1)
    weights = np.ones(len(stamps))
    for _ in range(iterations):
        w = np.repeat(np.sqrt(weights), 3)
        x = np.linalg.lstsq(A * w[:, None], b * w, rcond=None)[0]
        residual = np.linalg.norm((A @ x - b).reshape(-1, 3), axis=1)
        weights = np.where(residual <= huber_m, 1.0, huber_m / np.maximum(residual, 1e-12))
    gravity = x[6:9]
    return GravityFit(gravity * (GRAVITY / np.linalg.norm(gravity)), x[3:6])
