"""Stereo VO / VIO over recorded stereo tracks: initialisation from the first frames' stereo
motion, a PnP motion guess per frame, the iSAM2 smoother of ``slam_app.vio.estimator`` or (with
the IMU) the error-state EKF of ``slam_app.vio.msckf``."""

from __future__ import annotations

import time
from dataclasses import dataclass

import gtsam
import numpy as np

from slam_app.datasets.tracks import StereoTrackRecording
from slam_app.errors import InputError
from slam_app.imu.preintegration import check_imu, rotation_aligning
from slam_app.trajectory import Trajectory
from slam_app.types import ImuBatch
from slam_app.vio.estimator import CameraRig, VioEstimator, VioOptions
from slam_app.vio.msckf import MsckfEstimator, MsckfOptions
from slam_app.vio.stereo import motion_guess

INIT_FRAMES = 5  # frames whose stereo motion gives the initial velocity and acceleration


@dataclass(frozen=True)
class SmoothedStereo:
    trajectory: Trajectory  # T_world_cam0 per keyframe
    seconds_per_keyframe: float
    latency_s: np.ndarray  # per keyframe after the first
    estimator: VioEstimator | MsckfEstimator


def stereo_options(use_imu: bool, backend: str = "full", lag_s: float = 0.5,
                   marginalise_step_s: float = 0.0) -> VioOptions:
    """Car-scale settings in pixels; the factorization is the one that does not call the graph
    indeterminate in each mode on KITTI 00: Cholesky, except QR for the fixed-lag window without
    the IMU (measured; the full VO gives the same estimate either way, 10x faster with Cholesky).
    In the fixed-lag window the tracks are trimmed without the IMU (each stereo observation has
    its depth) and become landmarks with it: trimmed, gtsam called the IMU window's system
    indeterminate on KITTI 00 (bench/vio_backends.py's failed row)."""
    return VioOptions(use_imu=use_imu, keyframe_every=1, min_track_keyframes=2, landmark_distance_threshold_m=80.0,
                      outlier_threshold=5.0, rank_tolerance=1.0, velocity_prior_sigma=1.0,
                      factorization="QR" if backend == "fixed_lag" and not use_imu else "CHOLESKY",
                      backend=backend, lag_s=lag_s,
                      marginalise_step_s=marginalise_step_s, window_tracks="landmarks" if use_imu else "trim")


def initial_motion(recording: StereoTrackRecording, stamps: np.ndarray, frames: list[int]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Velocity (m/s) at the first frame and mean acceleration (m/s^2) over the first
    ``INIT_FRAMES`` steps, in the first left-camera frame, from chained stereo motion guesses."""
    c = recording.calibration
    T_first_cam = [np.eye(4)]
    for a, b in zip(frames[:INIT_FRAMES], frames[1:INIT_FRAMES + 1]):
        step = motion_guess(c, recording.frames[a][1], recording.frames[b][1])
        if step is None:
            raise InputError(f"frame {recording.frames[b][0]}", "too few stereo inliers to initialise")
        T_first_cam.append(T_first_cam[-1] @ step)
    t = np.array([stamps[recording.frames[i][0]] for i in frames[:INIT_FRAMES + 1]])
    positions = np.array([T[:3, 3] for T in T_first_cam])
    coefficients = np.polyfit(t - t[0], positions, 2)  # p = a/2 t^2 + v t + p0, per axis
    return coefficients[1], 2.0 * coefficients[0]


def first_covered_frame(recording: StereoTrackRecording, stamps: np.ndarray, imu: ImuBatch,
                        max_gap_s: float = 0.1, margin_s: float = 0.25) -> int:
    """Index (into recording.frames) of the first frame from which on the IMU has no gap longer
    than ``max_gap_s`` (gaps are logged), ``margin_s`` after the last gap or the first sample."""
    gaps = check_imu(imu, "IMU", max_gap_s)
    covered_from = max([start + length for start, length in gaps] + [float(imu.stamps[0])])
    for i, (frame, _) in enumerate(recording.frames):
        if stamps[frame] - margin_s > covered_from:
            return i
    raise InputError("IMU", f"no camera frame after the IMU's last gap (ends {covered_from:.3f} s)")


def smooth_stereo(recording: StereoTrackRecording, stamps: np.ndarray, frames: list[int],
                  imu: ImuBatch | None, T_imu_cam: np.ndarray | None,
                  imu_params: gtsam.PreintegrationCombinedParams | None,
                  measurement_sigma_px: float = 1.0, options: VioOptions | None = None,
                  ekf: MsckfOptions | None = None) -> SmoothedStereo:
    """Smooth ``frames`` (indices into ``recording.frames``; ``stamps[frame number]`` is its time,
    s). Returns the left-camera poses ``T_world_cam0``, the seconds per keyframe (the final step
    included) and each keyframe's latency (tracks in -> pose out, the PnP guess included).

    Without ``imu`` the world is the first camera frame; with it the world is gravity-aligned (z
    up, yaw of the first IMU pose 0): roll and pitch from the specific force minus the visual
    acceleration over the first frames (a car rarely starts still), velocity from the visual
    motion. The IMU must cover every interval (see ``first_covered_frame``). ``ekf``: the
    error-state EKF (:class:`MsckfEstimator`, it needs the IMU) instead of the smoother."""
    c = recording.calibration
    K = gtsam.Cal3_S2(c.fx, c.fy, c.skew, c.cx, c.cy)
    use_imu = imu is not None
    if use_imu and (T_imu_cam is None or imu_params is None):
        raise ValueError("an IMU needs T_imu_cam and imu_params")
    T_body_cam = np.asarray(T_imu_cam, float) if use_imu else np.eye(4)
    rig = CameraRig.stereo(K, c.baseline, T_body_cam, sigma=measurement_sigma_px)
    if ekf is not None and not use_imu:
        raise ValueError("the EKF needs an IMU: its prediction is the IMU's")
    estimator = (MsckfEstimator(imu_params, rig, ekf) if ekf is not None
                 else VioEstimator(imu_params, rig, options or stereo_options(use_imu)))
    velocity_cam0, accel_cam0 = initial_motion(recording, stamps, frames)
    T_world_body = np.eye(4)
    if use_imu:
        t0, t1 = (stamps[recording.frames[frames[i]][0]] for i in (0, INIT_FRAMES))
        window = (imu.stamps >= t0) & (imu.stamps <= t1)
        if not window.any():
            raise InputError("IMU", f"no samples between {t0:.3f} and {t1:.3f} s to initialise")
        up_body = imu.accel[window].mean(axis=0) - T_body_cam[:3, :3] @ accel_cam0
        T_world_body[:3, :3] = rotation_aligning(up_body, np.array([0.0, 0.0, 1.0]))
    velocity_world = T_world_body[:3, :3] @ T_body_cam[:3, :3] @ velocity_cam0
    previous = recording.frames[frames[0]]
    estimator.initialize(float(stamps[previous[0]]), T_world_body, velocity_world, gtsam.imuBias.ConstantBias(),
                         previous[1])
    started = time.perf_counter()
    T_cam_body = np.linalg.inv(T_body_cam)
    latency: list[float] = []
    for index in frames[1:]:
        frame = recording.frames[index]
        received = time.perf_counter()
        T_cam_step = motion_guess(c, previous[1], frame[1])
        guess = None if T_cam_step is None else T_body_cam @ T_cam_step @ T_cam_body
        guessed = time.perf_counter()
        if estimator.add_frame(float(stamps[frame[0]]), frame[1], imu, guess):
            latency.append(guessed - received + estimator.latency_seconds[-1])
        previous = frame
    keyframe_stamps, T_world_bodies = estimator.finish()
    per_keyframe = (time.perf_counter() - started) / max(len(keyframe_stamps) - 1, 1)
    return SmoothedStereo(Trajectory(keyframe_stamps, T_world_bodies @ T_body_cam), per_keyframe,
                          np.asarray(latency), estimator)
