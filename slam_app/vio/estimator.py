"""Keyframe visual-inertial smoother: CombinedImuFactor between keyframes and structureless
(smart) projection factors for feature tracks, in iSAM2 over the whole history.

Input is feature tracks (landmark id -> normalised or pixel coordinates per frame), so that
recorded tracks and a camera front-end go through the same door. A track's smart factor enters
iSAM2 once it has ``min_track_keyframes`` observations and is replaced (remove + add) at every
keyframe that sees it again; a track longer than ``max_track_keyframes`` starts over.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from slam_app.types import ImuBatch
from slam_app.vio.imu import bias_prior_noise, preintegrate

log = logging.getLogger(__name__)


@dataclass
class VioOptions:
    use_imu: bool = True
    use_vision: bool = True
    keyframe_every: int = 2  # camera frames per keyframe
    min_track_keyframes: int = 3
    max_track_keyframes: int = 30
    landmark_distance_threshold_m: float = 10.0  # room scale (EuRoC); raise it outdoors
    outlier_threshold: float = 0.02  # reprojection error (measurement units: normalised here) to reject a track
    # triangulation rank tolerance, in measurement units: gtsam's default 1.0 suits pixels and
    # declares almost every track degenerate in normalised coordinates
    rank_tolerance: float = 1e-4
    velocity_prior_sigma: float = 0.1
    pose_prior_sigmas: tuple[float, float] = (1e-3, 1e-3)  # rad, m


@dataclass
class _Track:
    observations: list[tuple[int, np.ndarray]] = field(default_factory=list)
    factor_index: int | None = None  # slot of its smart factor in iSAM2, once added


class VioEstimator:
    """Full smoother over keyframes X(k) (T_world_imu), V(k), B(k)."""

    def __init__(self, imu_params: gtsam.PreintegrationCombinedParams, K: gtsam.Cal3_S2, T_imu_cam: np.ndarray,
                 measurement_sigma: float, options: VioOptions | None = None) -> None:
        self.params = imu_params
        self.K = K
        self.body_P_sensor = gtsam.Pose3(T_imu_cam)
        self.noise = gtsam.noiseModel.Isotropic.Sigma(2, measurement_sigma)
        self.options = options or VioOptions()
        smart = gtsam.SmartProjectionParams()
        smart.setDegeneracyMode(gtsam.DegeneracyMode.ZERO_ON_DEGENERACY)
        smart.setLandmarkDistanceThreshold(self.options.landmark_distance_threshold_m)
        smart.setDynamicOutlierRejectionThreshold(self.options.outlier_threshold)
        smart.setRankTolerance(self.options.rank_tolerance)
        # JACOBIAN_SVD: the HESSIAN mode makes iSAM2 fail (indeterminate) on the tracks of the
        # static start, whose triangulation is nearly degenerate
        smart.setLinearizationMode(gtsam.LinearizationMode.JACOBIAN_SVD)
        self.smart_params = smart
        isam_params = gtsam.ISAM2Params()
        isam_params.setRelinearizeThreshold(0.01)
        # QR: Cholesky calls the IMU chain indeterminate (bias random-walk information ~1e10)
        isam_params.setFactorization("QR")
        self.isam = gtsam.ISAM2(isam_params)
        self.tracks: dict[int, _Track] = {}
        self.stamps: list[float] = []
        self.frame_count = 0
        self.smart_factors = 0
        self.update_seconds: list[float] = []
        self._state: gtsam.NavState | None = None
        self._bias = gtsam.imuBias.ConstantBias()

    def initialize(self, stamp: float, T_world_imu: np.ndarray, velocity: np.ndarray,
                   bias: gtsam.imuBias.ConstantBias) -> None:
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        rot, trans = self.options.pose_prior_sigmas
        pose = gtsam.Pose3(T_world_imu)
        pose_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([rot] * 3 + [trans] * 3))
        velocity_noise = gtsam.noiseModel.Isotropic.Sigma(3, self.options.velocity_prior_sigma)
        graph.add(gtsam.PriorFactorPose3(X(0), pose, pose_noise))
        graph.add(gtsam.PriorFactorVector(V(0), velocity, velocity_noise))
        graph.add(gtsam.PriorFactorConstantBias(B(0), bias, bias_prior_noise()))
        values.insert(X(0), pose)
        values.insert(V(0), velocity)
        values.insert(B(0), bias)
        self.isam.update(graph, values)
        self.stamps = [stamp]
        self._state = gtsam.NavState(pose, velocity)
        self._bias = bias

    def add_frame(self, stamp: float, observations: dict[int, tuple[float, float]], imu: ImuBatch) -> bool:
        """One camera frame; returns True when it became a keyframe."""
        self.frame_count += 1
        if (self.frame_count - 1) % self.options.keyframe_every != 0 or stamp <= self.stamps[-1]:
            return False
        k = len(self.stamps)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        pim = preintegrate(imu, self.stamps[-1], stamp, self._bias, self.params)
        predicted = pim.predict(self._state, self._bias)
        values.insert(X(k), predicted.pose())
        values.insert(V(k), predicted.velocity())
        values.insert(B(k), self._bias)
        if self.options.use_imu:
            graph.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim))
        else:
            # vision-only ablation: velocity and bias held by priors; a very weak pose prior (10 m,
            # 1 rad) at the IMU-predicted guess fixes monocular gauge and scale numerically only
            graph.add(gtsam.BetweenFactorConstantBias(B(k - 1), B(k), gtsam.imuBias.ConstantBias(),
                                                      gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
            graph.add(gtsam.PriorFactorVector(V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 100.0)))
            graph.add(gtsam.PriorFactorPose3(X(k), predicted.pose(),
                                             gtsam.noiseModel.Diagonal.Sigmas(np.array([1.0] * 3 + [10.0] * 3))))
        self.stamps.append(stamp)
        remove: list[int] = []
        emitted: list[_Track] = []
        if self.options.use_vision:
            for landmark in list(self.tracks):  # tracks that ended: their last factor stays as it is
                if landmark not in observations:
                    del self.tracks[landmark]
            for landmark, uv in observations.items():
                track = self.tracks.setdefault(landmark, _Track())
                track.observations.append((k, np.asarray(uv, float)))
                if len(track.observations) >= self.options.min_track_keyframes:
                    # replace the track's smart factor with one holding every observation so far
                    if track.factor_index is not None:
                        remove.append(track.factor_index)
                    self._emit(track, graph)
                    emitted.append(track)
                if len(track.observations) >= self.options.max_track_keyframes:
                    del self.tracks[landmark]  # start a new track for this landmark
        started = time.perf_counter()
        result = self.isam.update(graph, values, remove)
        new_indices = list(result.getNewFactorsIndices())
        offset = graph.size() - len(emitted)  # smart factors were added after the IMU factors
        for i, track in enumerate(emitted):
            track.factor_index = new_indices[offset + i]
        estimate = self.isam.calculateEstimate()
        self.update_seconds.append(time.perf_counter() - started)
        self._state = gtsam.NavState(estimate.atPose3(X(k)), estimate.atVector(V(k)))
        self._bias = estimate.atConstantBias(B(k))
        return True

    def _emit(self, track: _Track, graph: gtsam.NonlinearFactorGraph) -> None:
        if len(track.observations) < self.options.min_track_keyframes:
            return
        factor = gtsam.SmartProjectionPoseFactorCal3_S2(self.noise, self.K, self.body_P_sensor, self.smart_params)
        for k, uv in track.observations:
            factor.add(gtsam.Point2(*uv), X(k))
        graph.add(factor)
        self.smart_factors += 1

    def finish(self) -> tuple[np.ndarray, np.ndarray]:
        """Returns keyframe stamps (N,) and T_world_imu (N, 4, 4)."""
        self.isam.update()
        estimate = self.isam.calculateEstimate()
        poses = np.stack([estimate.atPose3(X(k)).matrix() for k in range(len(self.stamps))])
        return np.asarray(self.stamps), poses
