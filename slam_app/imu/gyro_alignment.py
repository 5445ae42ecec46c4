"""Camera-IMU time offset and the gyro's effective noise, measured against visual odometry.

The rotation between two camera frames that a stereo VO estimates and the rotation the gyro
integrates over the same interval differ by the gyro noise, the VO's own rotation error, a
near-constant gyro bias, and whatever the clock alignment gets wrong. Sliding the IMU clock
over a grid and keeping the offset with the smallest residual estimates the time offset (as the
data README's fit of omega_z against the ground truth does, but against the VO: no ground truth
is used). The residual left at that offset, per interval, bounds the gyro's error over a frame
interval from above. When it is far larger than the data sheet's white noise, the sheet's
noise makes the IMU over-confident in the smoother (unmodelled timing jitter, axis
misalignment, scale factor), and the measured density is the honest one to use.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from slam_app.imu.preintegration import integrate_rotations
from slam_app.trajectory import Trajectory
from slam_app.types import ImuBatch, ImuNoise

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GyroAlignment:
    """``offset_s``: the IMU's clock ahead of the camera's (or lidar's): the gyro over the camera
    interval [t0, t1] is read over [t0 + offset, t1 + offset], and ``imu.shifted(offset_s)``
    puts the IMU on the camera clock. ``residual_rad``:
    robust per-axis std (rad, IMU frame) of the gyro-minus-VO rotation per interval at that
    offset, constant bias removed. ``gyro_noise_density``: that residual as a white-noise
    density, rad/s/sqrt(Hz) (rms over axes, divided by the square root of the median interval).
    ``rms_noise_density``: the same from the residuals' plain RMS (median removed): what a
    Gaussian factor with no robust kernel must carry, since the tails count there in full.
    ``offset_sigma_s``: how well the data fix the offset (:func:`_offset_sigma`).
    ``offsets_s`` / ``costs``: the searched grid and its robust residual (rad^2)."""

    offset_s: float
    residual_rad: np.ndarray
    gyro_noise_density: float
    offsets_s: np.ndarray
    costs: np.ndarray
    rms_noise_density: float
    offset_sigma_s: float

    def offset_determined(self, precision_s: float = 0.005) -> bool:
        """Whether the data fix the offset to ``precision_s`` (``offset_sigma_s``)."""
        return self.offset_sigma_s <= precision_s


def _offset_sigma(stamps: np.ndarray, imu: ImuBatch, offset_s: float, residual_rad: np.ndarray,
                  smooth_s: float = 0.05) -> float:
    """The offset's standard deviation, linearised: shifting the intervals by ``d`` changes
    each interval's gyro rotation by ``d (omega(t1) - omega(t0))``, so the offset's information
    is ``sum |omega(t1) - omega(t0)|^2 / sigma^2`` (``sigma``: the residual per axis). A path
    that turns at a constant rate (or not at all) has none, however small its residual.
    ``omega`` at a time: the gyro's mean over +-``smooth_s``, and the share its white noise adds
    to the sum (each sample's variance from consecutive differences) taken off."""
    t = stamps + offset_s
    hi = np.minimum(np.searchsorted(imu.stamps, t + smooth_s), len(imu))
    lo = np.minimum(np.searchsorted(imu.stamps, t - smooth_s), hi - 1)
    count = (hi - lo).astype(np.float64)
    cumulative = np.vstack([np.zeros((1, 3)), np.cumsum(imu.gyro, axis=0)])
    rate = (cumulative[hi] - cumulative[lo]) / count[:, None]
    span = slice(int(lo.min()), int(hi.max()))
    sample_variance = np.sum(np.mean(np.diff(imu.gyro[span], axis=0) ** 2, axis=0) / 2.0)  # summed over axes
    noise = sample_variance * float(np.sum(1.0 / count[1:] + 1.0 / count[:-1]))
    change = float(np.sum(np.diff(rate, axis=0) ** 2)) - noise
    variance = float(np.mean(residual_rad**2))
    return float(np.sqrt(variance / change)) if change > 0 else float("inf")


def _vo_rotations(trajectory: Trajectory, R_imu_cam: np.ndarray) -> np.ndarray:
    """(N-1, 3, 3) rotations between consecutive camera poses, in the IMU frame."""
    R = trajectory.poses[:, :3, :3]
    R_cam_steps = np.einsum("nji,njk->nik", R[:-1], R[1:])  # R_k^T R_k+1
    return R_imu_cam @ R_cam_steps @ R_imu_cam.T


def _residuals(stamps: np.ndarray, R_vo: np.ndarray, imu: ImuBatch, offset_s: float) -> np.ndarray:
    R_gyro = integrate_rotations(imu.shifted(offset_s), stamps[:-1], stamps[1:])
    return Rotation.from_matrix(np.einsum("nji,njk->nik", R_gyro, R_vo)).as_rotvec()


def rotation_residuals(trajectory: Trajectory, imu: ImuBatch, R_imu_cam: np.ndarray,
                       offset_s: float = 0.0) -> np.ndarray:
    """(N-1, 3) rotation vectors ``Log(R_gyro^T R_vo)`` (rad, IMU frame) between consecutive
    camera poses ``T_world_cam`` of ``trajectory``, the gyro integrated (zero bias) over each
    interval shifted by ``offset_s``. The IMU must cover every shifted interval."""
    return _residuals(trajectory.stamps, _vo_rotations(trajectory, R_imu_cam), imu, offset_s)


def _robust_std(residuals: np.ndarray) -> np.ndarray:
    centred = residuals - np.median(residuals, axis=0)  # a constant gyro bias
    return 1.4826 * np.median(np.abs(centred), axis=0)


def align_gyro(trajectory: Trajectory, imu: ImuBatch, R_imu_cam: np.ndarray, search_s: float = 0.1,
               step_s: float = 0.002) -> GyroAlignment:
    """Time offset (grid of ``step_s`` over +-``search_s``, refined by a parabola through the best
    three) and effective gyro noise from VO rotations. The trajectory should turn: on a straight
    line the residual barely depends on the offset (a flat cost is logged)."""
    if len(trajectory) < 10:
        raise ValueError(f"{len(trajectory)} poses: too few to align the gyro with")
    offsets = np.arange(-search_s, search_s + 0.5 * step_s, step_s)
    R_vo = _vo_rotations(trajectory, R_imu_cam)  # the same at every offset
    costs = np.array([float(np.sum(_robust_std(_residuals(trajectory.stamps, R_vo, imu, d)) ** 2))
                      for d in offsets])
    best = int(np.argmin(costs))
    offset = float(offsets[best])
    if 0 < best < len(offsets) - 1:
        c_left, c_mid, c_right = costs[best - 1:best + 2]
        curvature = c_left - 2 * c_mid + c_right
        if curvature > 0:
            offset += 0.5 * step_s * (c_left - c_right) / curvature
    else:
        log.warning("gyro alignment: best offset at the edge of the +-%.3f s search", search_s)
    if costs.max() < 1.1 * costs.min():
        log.warning("gyro alignment: the residual hardly depends on the offset (no turns?)")
    residuals = _residuals(trajectory.stamps, R_vo, imu, offset)
    residual = _robust_std(residuals)
    interval = float(np.median(np.diff(trajectory.stamps)))
    density = float(np.sqrt(np.mean(residual**2)) / np.sqrt(interval))
    rms = float(np.sqrt(np.mean((residuals - np.median(residuals, axis=0)) ** 2)) / np.sqrt(interval))
    log.info("gyro alignment: offset %+.4f s, residual %s mrad per %.3f s interval, density %.2e rad/s/sqrt(Hz)",
             offset, np.round(1e3 * residual, 3).tolist(), interval, density)
    sigma = _offset_sigma(trajectory.stamps, imu, offset, residual)
    return GyroAlignment(offset, residual, density, offsets, costs, rms, sigma)


def with_measured_gyro_noise(noise: ImuNoise, alignment: GyroAlignment) -> ImuNoise:
    """The data sheet's noise with the gyro white noise raised to the measured density when
    that is larger (it never lowers it: the VO's own error is inside the measurement)."""
    return replace(noise, gyro_noise_density=max(noise.gyro_noise_density, alignment.gyro_noise_density))
