"""IMU preintegration factors between lidar keyframes (lidar-inertial): one
``CombinedImuFactor`` per keyframe step in the keyframe pose graph, with a velocity and a bias
per keyframe.

Frames: the graph's poses are ``T_world_lidar`` in the odometry world (the first lidar frame,
not gravity-aligned). gtsam's preintegration takes the IMU's pose in the body (= lidar) frame
(``body_P_sensor``; it moves the specific force to the lidar with the centripetal term, the
preintegration here adds the tangential one) and the gravity vector in that world, fitted to the
first keyframes' positions (:func:`gravity_from_positions`).
"""

from __future__ import annotations

import logging
from bisect import bisect_right
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X
from scipy.linalg import block_diag

from slam_app.graph.factor_edges import imu_edges, velocity_bias_covariances
from slam_app.graph.pose_graph import Edge, PoseGraph
from slam_app.imu.gravity import GravityFit, gravity_from_positions
from slam_app.imu.gyro_alignment import align_gyro
from slam_app.imu.lidar_imu_alignment import align_lidar_imu, hand_eye_rotation
from slam_app.imu.preintegration import bias_prior_noise, bias_walk_noise, combined_params, preintegrate
from slam_app.imu.samples import ImuSamples, covered_without_gap, gap_free_since
from slam_app.trajectory import Trajectory
from slam_app.types import ImuBatch, ImuNoise, Keyframe

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class LidarImu:
    """The IMU's noise and its pose in the lidar frame, and its samples on the lidar clock
    (more arrive through ``samples.append``). ``calibrated`` False: nothing calibrates this IMU
    (a bag): the noise is a data sheet's guess, the pose a start for the rotation and the
    clock offset the chain estimates before it uses the IMU (the lever arm stays as given)."""

    noise: ImuNoise
    T_lidar_imu: np.ndarray
    samples: ImuSamples = field(default_factory=ImuSamples)
    calibrated: bool = True

    @property
    def imu(self) -> ImuBatch:
        return self.samples.batch


class ImuChain:
    """Adds V(k), B(k) and the IMU factor k-1 -> k as keyframes arrive.

    The chain starts at the first keyframe after which the IMU has no gap over ``max_gap_s``
    (keyframes before it, recorded before the IMU started or across a gap in it, stay
    lidar-only), once the keyframes from there span ``init_window_s``: gravity in the odometry
    world is then fitted to the keyframe positions of that window (``gravity_from_positions``),
    which holds while the platform turns or accelerates; the keyframes of the window get their
    factors then.

    ``measure_gyro``: before that, the gyro is aligned with the window's keyframe rotations
    (:func:`align_gyro`) and its white noise raised to the RMS of its rotations against the
    lidar's (the lidar's own error is inside that figure, so it bounds the gyro's from above;
    never below the data sheet's). An uncalibrated IMU (``LidarImu.calibrated``) has its rotation
    to the lidar and its clock offset estimated there too, and applied; a calibrated one keeps its
    clock (the offset found is reported: a short window that starts with poor registrations can
    misplace it). ``calibration`` reports what was measured."""

    def __init__(self, link: LidarImu, graph: PoseGraph, velocity_prior_sigma: float = 1.0,
                 init_window_s: float = 10.0, max_gap_s: float = 0.1, measure_gyro: bool = True,
                 offset_search_s: float = 0.1) -> None:
        self.link = link
        self.graph = graph
        self.velocity_prior_sigma = velocity_prior_sigma
        self.init_window_s = init_window_s
        self.max_gap_s = max_gap_s
        self.measure_gyro = measure_gyro
        self.offset_search_s = offset_search_s
        self.clock_offset_s = 0.0  # the IMU's interval for lidar [t0, t1] is [t0 + offset, t1 + offset]
        self.noise = link.noise  # the noise the factors use (the link's, or with the measured gyro)
        self.T_lidar_imu = link.T_lidar_imu  # the link's, or (uncalibrated) with the rotation estimated
        self.calibration: dict | None = None
        self.first: int | None = None  # the chain's first keyframe (index), once it has started
        self.params: gtsam.PreintegrationCombinedParams | None = None
        self.gravity_world: np.ndarray | None = None
        self._first_velocity: np.ndarray | None = None  # the lidar's, odometry world, from the gravity fit
        self.factors = 0
        self.gap_keyframes: list[int] = []  # keyframes whose step from the one before the IMU did not cover
        self._linked = 0  # keyframes already in the IMU chain
        self.steps: list[tuple[int, int, gtsam.PreintegratedCombinedMeasurements]] = []

    def __setstate__(self, state: dict) -> None:
        """A checkpoint of a run that predates the gap list carries its count only (not kept)."""
        state = {key: value for key, value in state.items() if key != "skipped"}
        self.__dict__.update({"gap_keyframes": [], **state})

    @property
    def skipped(self) -> int:
        """Keyframe steps the IMU did not cover (no IMU factor)."""
        return len(self.gap_keyframes)

    def _gravity(self, keyframes: list[Keyframe]) -> GravityFit:
        t0, t1 = keyframes[0].stamp, keyframes[-1].stamp
        imu = self.link.imu
        shift = self.clock_offset_s
        if not self.link.samples.covers(t0 + shift, t1 + shift):
            span = f"{imu.stamps[0]:.3f}-{imu.stamps[-1]:.3f} s" if len(imu) else "no samples"
            raise ValueError(f"IMU ({span}) does not cover the first {self.init_window_s} s of keyframes "
                             f"({t0:.3f}-{t1:.3f} s)")
        T_world_imu = [self.graph.pose(k.id) @ self.T_lidar_imu for k in keyframes]
        return gravity_from_positions(np.array([k.stamp for k in keyframes]) + shift, np.stack(T_world_imu), imu)

    def _measure(self, keyframes: list[Keyframe], resumed: float, margin_s: float = 0.2) -> bool:
        """The gyro against the window's keyframes (those ``margin_s`` inside the samples'
        gap-free span, for the offset search): its effective white noise, the clock offset
        (applied for an uncalibrated IMU, whose clock nothing else gives; else reported) and,
        for an uncalibrated IMU, its rotation to the lidar (hand-eye: a closed-form start, then
        :func:`align_lidar_imu`). Whether it measured (False: too few keyframes yet)."""
        imu = self.link.imu
        inside = [k for k in keyframes if resumed + margin_s <= k.stamp <= imu.stamps[-1] - margin_s]
        if len(inside) < 10:
            self.calibration = {"skipped": f"{len(inside)} keyframes inside the IMU's span (10 needed)"}
            return False
        trajectory = Trajectory(np.array([k.stamp for k in inside]), np.stack([self.graph.pose(k.id) for k in inside]))
        report: dict = {}
        if self.link.calibrated:
            found = align_gyro(trajectory, imu, self.T_lidar_imu[:3, :3].T, self.offset_search_s)
        else:
            start = hand_eye_rotation(trajectory, imu)
            aligned = align_lidar_imu(trajectory, imu, start, self.offset_search_s)
            found = aligned.gyro
            self.T_lidar_imu = self.T_lidar_imu.copy()
            self.T_lidar_imu[:3, :3] = aligned.R_imu_lidar.T
            report = {"R_imu_lidar": aligned.R_imu_lidar.tolist(),
                      "unobserved_axes_imu": aligned.unobserved_axes.tolist()}
            log.info("lidar-inertial: the uncalibrated IMU's rotation to the lidar estimated over %d keyframes "
                     "(%d axis(es) the refinement could not improve)", len(inside), len(aligned.unobserved_axes))
        determined = found.offset_determined()
        applied = determined and not self.link.calibrated
        if applied:
            self.clock_offset_s = found.offset_s
        elif not determined:
            log.warning("lidar-inertial: the gyro alignment did not fix the clock offset (the window did not turn "
                        "enough)")
        sheet = self.link.noise.gyro_noise_density
        self.noise = replace(self.link.noise, gyro_noise_density=max(sheet, found.rms_noise_density))
        self.calibration = {
            "keyframes": len(inside), "calibrated": self.link.calibrated, "clock_offset_s": found.offset_s,
            "clock_offset_sigma_s": found.offset_sigma_s, "clock_offset_determined": determined,
            "clock_offset_applied": applied,
            "gyro_noise_density_sheet": sheet, "gyro_noise_density_rms": found.rms_noise_density,
            "gyro_noise_density_robust": found.gyro_noise_density,
            "gyro_noise_density_used": self.noise.gyro_noise_density, **report}
        log.info("lidar-inertial: gyro against the lidar over %d keyframes: clock offset %+.4f s (%s), white noise "
                 "%.2e rad/s/sqrt(Hz) (data sheet %.2e)", len(inside), found.offset_s,
                 "applied" if applied else "reported", self.noise.gyro_noise_density, sheet)
        return True

    @property
    def lever_arm(self) -> np.ndarray:
        """The lidar's origin in the IMU frame (m): the preintegration adds the tangential
        acceleration there that gtsam's ``body_P_sensor`` leaves out."""
        return np.linalg.inv(self.T_lidar_imu)[:3, 3]

    def latest_bias(self) -> gtsam.imuBias.ConstantBias:
        """The bias estimate of the newest keyframe in the chain (the chain must have started)."""
        return self.graph.extra_value(B(self._linked - 1))

    def predicted_motion(self, keyframe: Keyframe, stamp: float) -> np.ndarray | None:
        """The lidar's pose at ``stamp`` in ``keyframe``'s frame as the IMU predicts it from the
        graph's estimate of that keyframe (pose, velocity, bias) and the samples in between; None
        before the chain has linked the keyframe, or where the samples do not cover the span."""
        if self.params is None or self._linked <= keyframe.id or keyframe.id < self.first:
            return None
        t0, t1 = keyframe.stamp + self.clock_offset_s, stamp + self.clock_offset_s
        if not covered_without_gap(self.link.imu.stamps, t0, t1, self.max_gap_s):
            return None
        bias = self.graph.extra_value(B(keyframe.id))
        T_world_keyframe = self.graph.pose(keyframe.id)
        state = gtsam.NavState(gtsam.Pose3(T_world_keyframe), np.asarray(self.graph.extra_value(V(keyframe.id))))
        pim = preintegrate(self.link.imu, t0, t1, bias, self.params, lever_arm=self.lever_arm)
        predicted = pim.predict(state, bias)
        return np.linalg.inv(T_world_keyframe) @ predicted.pose().matrix()

    def _make_params(self, gravity: np.ndarray) -> gtsam.PreintegrationCombinedParams:
        params = combined_params(self.noise, gravity_vector=gravity)
        params.setBodyPSensor(gtsam.Pose3(self.T_lidar_imu))
        log.info("lidar-inertial: gravity in the odometry world %s", np.round(gravity, 3).tolist())
        return params

    def _first_covered(self, keyframes: list[Keyframe]) -> int | None:
        """The first keyframe from which the samples run to the newest keyframe without a gap
        (on the IMU's clock: ``clock_offset_s`` later)."""
        shift = self.clock_offset_s
        resumed = gap_free_since(self.link.imu.stamps, keyframes[-1].stamp + shift, self.max_gap_s)
        if resumed is None:
            return None
        return next((k for k, keyframe in enumerate(keyframes) if keyframe.stamp + shift >= resumed), None)

    def _reached_count(self, keyframes: list[Keyframe]) -> int:
        """How many keyframes the samples reach (stamps up to the newest sample's, on the IMU's
        clock): a streamed IMU (a bag) delivers a keyframe's samples after its scan."""
        imu = self.link.imu
        if not len(imu):
            return 0
        return bisect_right(keyframes, imu.stamps[-1], key=lambda k: k.stamp + self.clock_offset_s)

    def add(self, keyframes: list[Keyframe], final: bool = False) -> None:
        """Call after the graph got node ``keyframes[-1]`` (its current estimates are used).
        Keyframes the samples do not reach yet are linked on a later call; ``final`` (the end of
        the recording) links them all, those the samples never reached without an IMU factor."""
        reached = len(keyframes) if final else self._reached_count(keyframes)
        if self.params is None:
            if not reached or not self._start(keyframes[:reached]):
                return
            reached = len(keyframes) if final else self._reached_count(keyframes)  # (the clock offset found moves it)
        while self._linked < reached:
            self._link(keyframes, self._linked)
            self._linked += 1

    def _start(self, keyframes: list[Keyframe]) -> bool:
        """Start the chain on ``keyframes`` (those the samples reach) once the window is full:
        the gyro measured (``measure_gyro``, or an uncalibrated IMU), gravity and the first
        velocity fitted; whether it started."""
        first = self._first_covered(keyframes)
        if first is None:
            return False
        window = keyframes[first:]
        if window[-1].stamp - window[0].stamp < self.init_window_s or len(window) < 6:
            return False
        measured = self.calibration is not None and "skipped" not in self.calibration
        if (self.measure_gyro or not self.link.calibrated) and not measured:  # once
            resumed = gap_free_since(self.link.imu.stamps, keyframes[-1].stamp, self.max_gap_s)
            if not self._measure(window, resumed) and not self.link.calibrated:
                return False  # an uncalibrated IMU waits until its rotation is estimated
            keyframes = keyframes[:self._reached_count(keyframes)]  # the offset found moves the IMU's clock
            first = self._first_covered(keyframes) if keyframes else None
            if first is None:
                return False
            window = keyframes[first:]
            if len(window) < 6:
                return False
        fit = self._gravity(window)
        if first:
            log.info("lidar-inertial: the IMU chain starts at keyframe %d (%.3f s); the %d before stay lidar-only",
                     first, keyframes[first].stamp, first)
        self.first = first
        self._linked = first
        self.gravity_world = fit.gravity
        self.params = self._make_params(fit.gravity)
        self._first_velocity = self._lidar_velocity(keyframes[first], fit.velocity)
        return True

    def _lidar_velocity(self, keyframe: Keyframe, v_world_imu: np.ndarray) -> np.ndarray:
        """The lidar's velocity (the graph's body: gtsam's ``body_P_sensor`` convention) from
        the IMU's, with the lever arm: ``v_lidar = v_imu + R_world_imu (omega x p_imu_lidar)``."""
        imu = self.link.imu
        i = int(np.clip(np.searchsorted(imu.stamps, keyframe.stamp + self.clock_offset_s), 0, len(imu) - 1))
        T_world_imu = self.graph.pose(keyframe.id) @ self.T_lidar_imu
        p_imu_lidar = np.linalg.inv(self.T_lidar_imu)[:3, 3]
        return v_world_imu + T_world_imu[:3, :3] @ np.cross(imu.gyro[i], p_imu_lidar)

    def _link(self, keyframes: list[Keyframe], k: int) -> None:
        if k == self.first:
            # from the gravity fit, not from the first odometry step: that is the registration
            # most often wrong (the first scan is not deskewed), and the prior would carry it
            velocity = self._first_velocity
            self.graph.add_factor("imu_prior", gtsam.PriorFactorVector(
                V(k), velocity, gtsam.noiseModel.Isotropic.Sigma(3, self.velocity_prior_sigma)), {V(k): velocity})
            bias = gtsam.imuBias.ConstantBias()
            self.graph.add_factor("imu_prior", gtsam.PriorFactorConstantBias(B(k), bias, bias_prior_noise(0.01, 0.1)),
                                  {B(k): bias})
            return
        previous, current = keyframes[k - 1], keyframes[k]
        imu = self.link.imu
        dt = current.stamp - previous.stamp
        t0, t1 = previous.stamp + self.clock_offset_s, current.stamp + self.clock_offset_s  # on the IMU's clock
        bias = self.graph.extra_value(B(k - 1))
        velocity = (self.graph.pose(k)[:3, 3] - self.graph.pose(k - 1)[:3, 3]) / dt
        if not covered_without_gap(imu.stamps, t0, t1, self.max_gap_s):
            # no IMU over the step: keep the chain (velocity and bias random walk) without it
            self.gap_keyframes.append(k)
            log.warning("keyframes %d-%d: IMU does not cover %.3f-%.3f s; no IMU factor", k - 1, k,
                        previous.stamp, current.stamp)
            self.graph.add_factor("imu_gap", gtsam.BetweenFactorConstantBias(
                B(k - 1), B(k), gtsam.imuBias.ConstantBias(), bias_walk_noise(self.params, dt)),
                {B(k): bias, V(k): velocity})
            self.graph.add_factor("imu_gap", gtsam.PriorFactorVector(
                V(k), velocity, gtsam.noiseModel.Isotropic.Sigma(3, self.velocity_prior_sigma)), {})
            return
        pim = preintegrate(imu, t0, t1, bias, self.params, lever_arm=self.lever_arm)
        factor = gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim)
        self.graph.add_factor("imu", factor, {V(k): velocity, B(k): bias})
        self.steps.append((k - 1, k, pim))
        self.factors += 1

    def export_edges(self) -> list[Edge]:
        """The IMU factors as ``imu`` relative-pose edges from the graph's current estimate, with
        each step's velocity and bias uncertainty from their joint marginal in the whole graph;
        where Cholesky calls the graph indeterminate (it needs QR), from iSAM2's per-variable
        marginals, or else without it (logged)."""
        values = self.graph.values()
        keyframes = [i for i, _, _ in self.steps]
        if not keyframes:
            return []
        try:
            covariances = velocity_bias_covariances(gtsam.Marginals(self.graph.full_graph(), values), keyframes)
        except RuntimeError:
            log.info("lidar-inertial: the graph's marginals indeterminate, using iSAM2's")
            covariances = self._isam_velocity_bias_covariances(keyframes)
        return imu_edges(self.steps, values, covariances)

    def _isam_velocity_bias_covariances(self, keyframes: list[int]) -> dict[int, np.ndarray]:
        covariances = {}
        for k in keyframes:
            velocity, bias = self.graph.marginal_covariance(V(k)), self.graph.marginal_covariance(B(k))
            if velocity is None or bias is None:
                log.warning("lidar-inertial: no marginals; imu edges without state uncertainty")
                return {}
            covariances[k] = block_diag(velocity, bias)
        return covariances
