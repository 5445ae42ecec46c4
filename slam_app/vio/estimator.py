"""Keyframe visual-inertial smoother: CombinedImuFactor between keyframes and structureless
(smart) projection factors for feature tracks, in iSAM2 over the whole history.

Input is feature tracks per frame, so that recorded tracks and a camera front-end go through
the same door: landmark id -> ``(u, v)`` for a mono rig (normalised or pixel coordinates, as
the rig's calibration says), ``(u_left, u_right, v)`` pixels for a rectified stereo rig. Mono
tracks use ``SmartProjectionPoseFactor``; stereo tracks use ``SmartProjectionRigFactor`` with
both cameras of the rig (gtsam's Python wrapper has no smart *stereo* factor; the rig factor
triangulates from both views and stays structureless). A track's smart factor enters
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

from slam_app.graph import Edge, imu_edges, marginal_edges, velocity_bias_covariances
from slam_app.imu.preintegration import bias_prior_noise, preintegrate
from slam_app.types import ImuBatch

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
    # iSAM2 factorization. QR copes with the IMU chain's bias random-walk information (~1e10)
    # that Cholesky calls indeterminate on EuRoC mono; with stereo rig factors (HESSIAN mode) it
    # is the other way round when the IMU is on (KITTI 00): measured, see bench/vio_kitti_stereo.py
    factorization: str = "QR"
    final_batch: bool = False  # batch LM over the whole graph at the end


@dataclass(frozen=True, eq=False)
class CameraRig:
    """Cameras of one rig in the body (IMU) frame: intrinsics ``K`` shared by all, ``T_body_cams``
    (4x4 each; a rectified stereo pair differs by the baseline along the left camera's x) and the
    measurement sigma in the units of the tracks (pixels, or normalised coordinates when K is
    the identity calibration)."""

    K: gtsam.Cal3_S2
    T_body_cams: tuple[np.ndarray, ...]
    measurement_sigma: float

    @classmethod
    def mono(cls, K: gtsam.Cal3_S2, T_body_cam: np.ndarray, sigma: float) -> CameraRig:
        return cls(K, (np.asarray(T_body_cam, float),), sigma)

    @classmethod
    def stereo(cls, K: gtsam.Cal3_S2, baseline_m: float, T_body_cam0: np.ndarray, sigma: float) -> CameraRig:
        T_cam0_cam1 = np.eye(4)
        T_cam0_cam1[0, 3] = baseline_m
        T_body_cam0 = np.asarray(T_body_cam0, float)
        return cls(K, (T_body_cam0, T_body_cam0 @ T_cam0_cam1), sigma)

    @property
    def is_stereo(self) -> bool:
        return len(self.T_body_cams) == 2


@dataclass
class _Track:
    observations: list[tuple[int, np.ndarray]] = field(default_factory=list)
    factor_index: int | None = None  # slot of its smart factor in iSAM2, once added


class VioEstimator:
    """Full smoother over keyframes X(k) (T_world_imu), V(k), B(k)."""

    def __init__(self, imu_params: gtsam.PreintegrationCombinedParams, rig: CameraRig,
                 options: VioOptions | None = None) -> None:
        self.params = imu_params
        self.rig = rig
        self.noise = gtsam.noiseModel.Isotropic.Sigma(2, rig.measurement_sigma)
        self.options = options or VioOptions()
        smart = gtsam.SmartProjectionParams()
        smart.setDegeneracyMode(gtsam.DegeneracyMode.ZERO_ON_DEGENERACY)
        smart.setLandmarkDistanceThreshold(self.options.landmark_distance_threshold_m)
        smart.setDynamicOutlierRejectionThreshold(self.options.outlier_threshold)
        smart.setRankTolerance(self.options.rank_tolerance)
        if rig.is_stereo:
            # the rig factor supports only the HESSIAN mode; the stereo baseline keeps its
            # triangulation well-conditioned even when the platform stands still
            smart.setLinearizationMode(gtsam.LinearizationMode.HESSIAN)
            self._camera_set = gtsam.CameraSetPinholePoseCal3_S2()
            for T_body_cam in rig.T_body_cams:
                self._camera_set.push_back(gtsam.PinholePoseCal3_S2(gtsam.Pose3(T_body_cam), rig.K))
        else:
            # JACOBIAN_SVD: the HESSIAN mode makes iSAM2 fail (indeterminate) on the tracks of the
            # static start, whose triangulation is nearly degenerate
            smart.setLinearizationMode(gtsam.LinearizationMode.JACOBIAN_SVD)
            self.body_P_sensor = gtsam.Pose3(rig.T_body_cams[0])
        self.smart_params = smart
        isam_params = gtsam.ISAM2Params()
        isam_params.setRelinearizeThreshold(0.01)
        isam_params.setFactorization(self.options.factorization)
        self.isam = gtsam.ISAM2(isam_params)
        self.tracks: dict[int, _Track] = {}
        self.stamps: list[float] = []
        self.frame_count = 0
        self.update_seconds: list[float] = []
        self._state: gtsam.NavState | None = None
        self._previous_pose: gtsam.Pose3 | None = None  # keyframe before the last (constant velocity)
        self._bias = gtsam.imuBias.ConstantBias()
        self._imu_steps: list[tuple[int, int, gtsam.PreintegratedCombinedMeasurements]] = []
        self.final_graph: gtsam.NonlinearFactorGraph | None = None  # set by finish()
        self.final_estimate: gtsam.Values | None = None

    def initialize(self, stamp: float, T_world_imu: np.ndarray, velocity: np.ndarray,
                   bias: gtsam.imuBias.ConstantBias) -> None:
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        rot, trans = self.options.pose_prior_sigmas
        pose = gtsam.Pose3(T_world_imu)
        pose_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([rot] * 3 + [trans] * 3))
        velocity_noise = gtsam.noiseModel.Isotropic.Sigma(3, self.options.velocity_prior_sigma)
        graph.add(gtsam.PriorFactorPose3(X(0), pose, pose_noise))
        values.insert(X(0), pose)
        if self.options.use_imu:  # without the IMU the graph holds poses only
            graph.add(gtsam.PriorFactorVector(V(0), velocity, velocity_noise))
            graph.add(gtsam.PriorFactorConstantBias(B(0), bias, bias_prior_noise()))
            values.insert(V(0), velocity)
            values.insert(B(0), bias)
        self.isam.update(graph, values)
        self.stamps = [stamp]
        self._state = gtsam.NavState(pose, velocity)
        self._bias = bias

    def add_frame(self, stamp: float, observations: dict[int, tuple[float, ...]], imu: ImuBatch | None,
                  T_prev_body_guess: np.ndarray | None = None) -> bool:
        """One camera frame; returns True when it became a keyframe.

        ``T_prev_body_guess`` (optional) is a motion guess from the previous keyframe's body frame
        to this one (e.g. stereo PnP); it replaces the IMU prediction as the initial value.
        Without a guess and without the IMU the prediction is constant velocity."""
        self.frame_count += 1
        if (self.frame_count - 1) % self.options.keyframe_every != 0 or stamp <= self.stamps[-1]:
            return False
        if imu is None and self.options.use_imu:
            raise ValueError("use_imu is set but no IMU samples were given")
        k = len(self.stamps)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        pim = preintegrate(imu, self.stamps[-1], stamp, self._bias, self.params) if imu is not None else None
        if T_prev_body_guess is not None:
            pose_guess = self._state.pose().compose(gtsam.Pose3(T_prev_body_guess))
            velocity_guess = (pose_guess.translation() - self._state.pose().translation()) / (stamp - self.stamps[-1])
            predicted = gtsam.NavState(pose_guess, velocity_guess)
        elif pim is not None and self.options.use_imu:
            predicted = pim.predict(self._state, self._bias)
        elif pim is not None:
            # vision-only ablation with an IMU at hand: the guess is one preintegration step from
            # rest (no velocity is carried: IMU-only velocity drifts), held by the weak prior below
            predicted = pim.predict(gtsam.NavState(self._state.pose(), np.zeros(3)), self._bias)
        else:  # vision only: constant velocity (body-frame motion of the last keyframe step)
            step = gtsam.Pose3() if self._previous_pose is None else self._previous_pose.between(self._state.pose())
            predicted = gtsam.NavState(self._state.pose().compose(step), self._state.velocity())
        values.insert(X(k), predicted.pose())
        if self.options.use_imu:
            values.insert(V(k), predicted.velocity())
            values.insert(B(k), self._bias)
            graph.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim))
            self._imu_steps.append((k - 1, k, pim))
        else:
            # vision only (poses only): a very weak pose prior (10 m, 1 rad) at the predicted
            # guess fixes monocular gauge and scale numerically only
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
        offset = graph.size() - len(emitted)  # smart factors were added after the IMU / prior factors
        for i, track in enumerate(emitted):
            track.factor_index = new_indices[offset + i]
        estimate = self.isam.calculateEstimate()
        self.update_seconds.append(time.perf_counter() - started)
        self._previous_pose = self._state.pose()
        if self.options.use_imu:
            self._state = gtsam.NavState(estimate.atPose3(X(k)), estimate.atVector(V(k)))
            self._bias = estimate.atConstantBias(B(k))
        else:
            self._state = gtsam.NavState(estimate.atPose3(X(k)), predicted.velocity())
        return True

    def _emit(self, track: _Track, graph: gtsam.NonlinearFactorGraph) -> None:
        if len(track.observations) < self.options.min_track_keyframes:
            return
        if self.rig.is_stereo:
            factor = gtsam.SmartProjectionRigFactorPinholePoseCal3_S2(self.noise, self._camera_set, self.smart_params)
            for k, (u_left, u_right, v) in track.observations:
                factor.add(gtsam.Point2(u_left, v), X(k), 0)
                factor.add(gtsam.Point2(u_right, v), X(k), 1)
        else:
            factor = gtsam.SmartProjectionPoseFactorCal3_S2(self.noise, self.rig.K, self.body_P_sensor,
                                                            self.smart_params)
            for k, uv in track.observations:
                factor.add(gtsam.Point2(*uv), X(k))
        graph.add(factor)

    def finish(self) -> tuple[np.ndarray, np.ndarray]:
        """Returns keyframe stamps (N,) and T_world_imu (N, 4, 4); with ``final_batch`` the
        iSAM2 estimate is refined by batch Levenberg-Marquardt over the whole graph (iSAM2 takes
        one Gauss-Newton step per keyframe)."""
        self.isam.update()
        estimate = self.isam.calculateEstimate()
        factors = self.isam.getFactorsUnsafe()
        graph = gtsam.NonlinearFactorGraph()
        for i in range(factors.size()):
            if factors.exists(i):
                graph.add(factors.at(i))
        if self.options.final_batch:
            params = gtsam.LevenbergMarquardtParams()
            params.setMaxIterations(50)
            try:
                refined = gtsam.LevenbergMarquardtOptimizer(graph, estimate, params).optimize()
                log.info("VIO batch refinement: error %.1f -> %.1f", graph.error(estimate), graph.error(refined))
                estimate = refined
            except RuntimeError as exc:  # keep the incremental estimate
                log.warning("VIO batch refinement failed, keeping the iSAM2 estimate: %s",
                            str(exc).strip().splitlines()[0])
        self.final_graph, self.final_estimate = graph, estimate
        poses = np.stack([estimate.atPose3(X(k)).matrix() for k in range(len(self.stamps))])
        return np.asarray(self.stamps), poses

    def export_edges(self) -> list[Edge]:
        """After ``finish``: the smoother as pose-graph edges between consecutive keyframes
        (T_world_imu nodes): kind ``imu`` (each IMU factor's predicted motion from the estimated
        state, with the preintegration noise and the velocity / bias marginals) and kind ``vio``
        (the estimated motion with the information of the whole smoother's joint marginal). When
        gtsam cannot compute the marginals: imu edges with the preintegration noise only, no vio
        edges, a warning."""
        if self.final_estimate is None:
            raise RuntimeError("export_edges() needs finish() first")
        estimate = self.final_estimate
        pairs = [(k - 1, k) for k in range(1, len(self.stamps))]
        try:
            marginals = gtsam.Marginals(self.final_graph, estimate)
            covariances = velocity_bias_covariances(marginals, [i for i, _, _ in self._imu_steps])
            vio = marginal_edges(marginals, estimate, pairs, "vio")
        except RuntimeError as exc:  # Cholesky calls the system indeterminate
            log.warning("VIO marginals failed: imu edges without state uncertainty, no vio edges: %s",
                        str(exc).strip().splitlines()[0])
            covariances, vio = {}, []
        return imu_edges(self._imu_steps, estimate, covariances) + vio
