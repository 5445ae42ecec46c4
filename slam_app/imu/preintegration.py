"""IMU preintegration (gtsam CombinedImuFactor) and static initialisation.

Frames: the IMU frame is ``base``; ``world`` is gravity-aligned with z up. Specific force
reads about +9.81 m/s^2 along the up axis at rest.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from slam_app.errors import InputError
from slam_app.types import ImuBatch, ImuNoise

log = logging.getLogger(__name__)
GRAVITY = 9.81


def combined_params(noise: ImuNoise, gravity: float = GRAVITY, integration_sigma: float = 1e-4,
                    gravity_vector: np.ndarray | None = None) -> gtsam.PreintegrationCombinedParams:
    """gtsam parameters from continuous-time noise densities; the world is z-up, or has gravity
    ``gravity_vector`` (m/s^2, world frame) when one is given."""
    if gravity_vector is None:
        params = gtsam.PreintegrationCombinedParams.MakeSharedU(gravity)
    else:
        params = gtsam.PreintegrationCombinedParams(np.asarray(gravity_vector, dtype=np.float64))
    params.setGyroscopeCovariance(np.eye(3) * noise.gyro_noise_density**2)
    params.setAccelerometerCovariance(np.eye(3) * noise.accel_noise_density**2)
    params.setIntegrationCovariance(np.eye(3) * integration_sigma**2)
    params.setBiasOmegaCovariance(np.eye(3) * noise.gyro_random_walk**2)
    params.setBiasAccCovariance(np.eye(3) * noise.accel_random_walk**2)
    return params


def bias_prior_noise(gyro_sigma: float = 2e-3, accel_sigma: float = 0.1) -> gtsam.noiseModel.Diagonal:
    """Prior on the first bias (accel first, as gtsam's ConstantBias orders it): the combined
    factor no longer carries an initial bias covariance."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([accel_sigma] * 3 + [gyro_sigma] * 3))


def bias_walk_noise(params: gtsam.PreintegrationCombinedParams, dt: float) -> gtsam.noiseModel.Diagonal:
    """How far the biases random-walk over ``dt`` seconds at ``params``' densities (accel first,
    as gtsam's ConstantBias orders it): the tie between two biases with no IMU factor between."""
    sigmas = np.concatenate([np.sqrt(np.diag(params.getBiasAccCovariance())),
                             np.sqrt(np.diag(params.getBiasOmegaCovariance()))])
    return gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(max(dt, 0.0)) * sigmas)


def check_imu(imu: ImuBatch, source: str, max_gap_s: float = 0.1) -> list[tuple[float, float]]:
    """Raise InputError on samples out of order or repeated; return the gaps longer than
    ``max_gap_s`` as (start stamp, length s), each logged (preintegration bridges them, but
    the uncertainty it reports there is optimistic)."""
    steps = np.diff(imu.stamps)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = int(bad[0])
        raise InputError(source, f"IMU samples out of order at {i + 1}: {float(imu.stamps[i])!r} then "
                                 f"{float(imu.stamps[i + 1])!r}")
    gaps = [(float(imu.stamps[i]), float(steps[i])) for i in np.flatnonzero(steps > max_gap_s)]
    for start, length in gaps:
        log.warning("%s: IMU gap of %.3f s at %.3f s", source, length, start)
    return gaps


@dataclass(frozen=True)
class StaticInit:
    """Initial attitude (roll / pitch from gravity, yaw 0) and gyro bias from a still window."""

    R_world_imu: np.ndarray
    gyro_bias: np.ndarray
    start: int
    end: int

    def gravity_in_imu(self) -> np.ndarray:
        return self.R_world_imu.T @ np.array([0.0, 0.0, 1.0])

    def T_world_imu(self) -> np.ndarray:
        """The initial pose: this attitude at the world origin."""
        T = np.eye(4)
        T[:3, :3] = self.R_world_imu
        return T

    def bias(self) -> gtsam.imuBias.ConstantBias:
        """The initial bias: this gyro bias, zero accelerometer bias."""
        return gtsam.imuBias.ConstantBias(np.zeros(3), self.gyro_bias)


def find_static_window(imu: ImuBatch, window_s: float = 1.0, max_gyro_std: float = 0.01,
                       max_accel_std: float = 0.1, chunk_s: float = 0.1) -> tuple[int, int] | None:
    """First window of ``window_s`` in which the platform does not move: the means of its
    ``chunk_s`` chunks vary little (so rotor or engine vibration, which averages out within a
    chunk, does not count as motion) and the specific force is about g."""
    if len(imu) < 2:
        return None
    rate = 1.0 / float(np.median(np.diff(imu.stamps)))
    n = max(int(window_s * rate), 10)
    chunk = max(int(chunk_s * rate), 1)
    for start in range(0, len(imu) - n + 1, max(n // 4, 1)):
        stop = start + (n // chunk) * chunk
        gyro = imu.gyro[start:stop].reshape(-1, chunk, 3).mean(axis=1)
        accel = imu.accel[start:stop].reshape(-1, chunk, 3).mean(axis=1)
        still = gyro.std(axis=0).max() < max_gyro_std and accel.std(axis=0).max() < max_accel_std
        if still and abs(np.linalg.norm(accel.mean(axis=0)) - GRAVITY) < 0.3:
            return start, stop
    return None


def rotation_aligning(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation R with R @ a/|a| = b/|b|."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * (1.0 / (1.0 + c))


def static_init(imu: ImuBatch, source: str = "IMU", window_s: float = 1.0) -> StaticInit:
    """Gravity direction and gyro bias from the first still window (InputError without one)."""
    window = find_static_window(imu, window_s)
    if window is None:
        raise InputError(source, f"no static window of {window_s} s: initialise from motion instead")
    start, end = window
    mean_accel = imu.accel[start:end].mean(axis=0)
    R_world_imu = rotation_aligning(mean_accel, np.array([0.0, 0.0, 1.0]))
    return StaticInit(R_world_imu, imu.gyro[start:end].mean(axis=0), start, end)


def held_samples(imu: ImuBatch, t0: float, t1: float) -> Iterator[tuple[int, float]]:
    """(sample index, seconds) pieces covering ``t0``-``t1`` under zero-order hold: each sample
    holds until the next one, the sample before ``t0`` holds from ``t0``, the last piece is
    clipped exactly at ``t1``."""
    i = max(int(np.searchsorted(imu.stamps, t0, side="right")) - 1, 0)
    t = t0
    while t < t1 - 1e-12 and i < len(imu):
        t_next = min(imu.stamps[i + 1], t1) if i + 1 < len(imu) else t1
        if t_next > t:
            yield i, t_next - t
        t = t_next
        i += 1


#: Each side's window of :func:`angular_acceleration` (s).
ANGULAR_ACCELERATION_WINDOW_S = 0.05


def angular_acceleration(imu: ImuBatch, indices: np.ndarray, window_s: float = ANGULAR_ACCELERATION_WINDOW_S
                         ) -> np.ndarray:
    """(len(indices), 3) rad/s^2 at those samples, IMU frame: the mean gyro of the samples in
    the ``window_s`` after a sample less that of the ``window_s`` before it, over the time
    between their mean stamps (one side only at the ends of the samples). Summed over a run of
    samples it telescopes to the difference of the window-averaged rates at its two ends, so the
    gyro's white noise enters only there, divided by the square root of the window's samples."""
    n = len(imu)
    indices = np.asarray(indices, dtype=np.int64)
    if n < 2 or not len(indices):
        return np.zeros((len(indices), 3))
    around = imu.stamps[max(int(indices.min()) - 1, 0):min(int(indices.max()) + 2, n)]  # two samples at least
    spacing = float(np.median(np.diff(around)))
    half = max(int(round(window_s / spacing)), 1)
    lo, hi = max(int(indices.min()) - half, 0), min(int(indices.max()) + half + 1, n)
    gyro = np.vstack([np.zeros(3), np.cumsum(imu.gyro[lo:hi], axis=0)])
    stamps = np.concatenate([[0.0], np.cumsum(imu.stamps[lo:hi] - imu.stamps[lo])])
    local, held = indices - lo, hi - lo
    # each side's window; at the first (last) sample the sample itself stands for the side before (after) it
    before_start, before_end = np.maximum(local - half, 0), np.maximum(local, 1)
    after_start, after_end = np.where(local + 1 < held, local + 1, local), np.minimum(local + half + 1, held)
    count_before, count_after = before_end - before_start, after_end - after_start
    rate_before = (gyro[before_end] - gyro[before_start]) / count_before[:, None]
    rate_after = (gyro[after_end] - gyro[after_start]) / count_after[:, None]
    time_before = (stamps[before_end] - stamps[before_start]) / count_before
    time_after = (stamps[after_end] - stamps[after_start]) / count_after
    span = time_after - time_before
    return np.where(span[:, None] > 0, (rate_after - rate_before) / np.where(span > 0, span, 1.0)[:, None], 0.0)


def preintegrate(imu: ImuBatch, t0: float, t1: float, bias: gtsam.imuBias.ConstantBias,
                 params: gtsam.PreintegrationCombinedParams,
                 into: gtsam.PreintegratedCombinedMeasurements | None = None,
                 lever_arm: np.ndarray | None = None) -> gtsam.PreintegratedCombinedMeasurements:
    """Preintegrate the samples between ``t0`` and ``t1`` (:func:`held_samples`), into a new
    measurement or on into ``into`` (which then spans from its own start to ``t1``).

    ``lever_arm``: the body's origin in the IMU frame (m), for ``params`` whose
    ``body_P_sensor`` puts the IMU away from the body. gtsam moves the specific force to the
    body with the centripetal term only; this adds the tangential one, ``alpha x lever_arm``
    (:func:`angular_acceleration`), which a turn's onset or end makes as large as the
    accelerometer's noise over a keyframe step."""
    pim = gtsam.PreintegratedCombinedMeasurements(params, bias) if into is None else into
    pieces = list(held_samples(imu, t0, t1))
    if not pieces:
        return pim
    indices = np.fromiter((i for i, _ in pieces), dtype=np.int64, count=len(pieces))
    accel = imu.accel[indices]
    if lever_arm is not None:
        accel = accel + np.cross(angular_acceleration(imu, indices), np.asarray(lever_arm, dtype=np.float64))
    for (i, dt), a in zip(pieces, accel):
        pim.integrateMeasurement(a, imu.gyro[i], dt)
    return pim


def integrate_rotation(imu: ImuBatch, t0: float, t1: float, gyro_bias: np.ndarray | None = None) -> np.ndarray:
    """``R_imu(t0)_imu(t1)`` from the gyro (zero-order hold, as :func:`preintegrate`)."""
    return integrate_rotations(imu, np.array([t0]), np.array([t1]), gyro_bias)[0]


def integrate_rotations(imu: ImuBatch, t0: np.ndarray, t1: np.ndarray, gyro_bias: np.ndarray | None = None
                        ) -> np.ndarray:
    """(N, 3, 3) ``R_imu(t0_n)_imu(t1_n)`` for N intervals at once, each as :func:`integrate_rotation`:
    the pieces of :func:`held_samples` (identity for an interval with ``t1 <= t0``)."""
    t0, t1 = np.asarray(t0, dtype=np.float64), np.asarray(t1, dtype=np.float64)
    stamps, samples = imu.stamps, len(imu)
    R = np.tile(np.eye(3), (len(t0), 1, 1))
    if samples == 0 or len(t0) == 0:
        return R
    first = np.maximum(np.searchsorted(stamps, t0, side="right") - 1, 0)
    last = np.clip(np.searchsorted(stamps, t1, side="left") - 1, first, samples - 1)
    count = np.where(t0 < t1 - 1e-12, last - first + 1, 0)
    offsets = np.concatenate([[0], np.cumsum(count)])
    interval = np.repeat(np.arange(len(t0)), count)
    sample = first[interval] + np.arange(offsets[-1]) - offsets[interval]
    start = np.where(sample == first[interval], t0[interval], stamps[sample])
    end = np.where(sample == last[interval], t1[interval], stamps[np.minimum(sample + 1, samples - 1)])
    bias = np.zeros(3) if gyro_bias is None else np.asarray(gyro_bias, dtype=np.float64)
    turns = Rotation.from_rotvec((imu.gyro[sample] - bias) * np.maximum(end - start, 0.0)[:, None]).as_matrix()
    for piece in range(int(count.max())):  # the pieces in time order, all intervals together
        live = np.flatnonzero(count > piece)
        R[live] = R[live] @ turns[offsets[live] + piece]
    return R
