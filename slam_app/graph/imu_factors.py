"""IMU preintegration factors between lidar keyframes (lidar-inertial): one
``CombinedImuFactor`` per keyframe step in the keyframe pose graph, with a velocity and a bias
per keyframe.

Frames: the graph's poses are ``T_world_lidar`` in the odometry world (the first lidar frame,
not gravity-aligned). gtsam's preintegration takes the IMU's pose in the body (= lidar) frame
(``body_P_sensor``) and the gravity vector in that world, estimated from the specific force of
the first half second.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X
from scipy.linalg import block_diag

from slam_app.graph.factor_edges import imu_edges, velocity_bias_covariances
from slam_app.graph.pose_graph import Edge, PoseGraph
from slam_app.imu.gravity import GravityFit, gravity_from_positions
from slam_app.imu.preintegration import bias_prior_noise, combined_params, preintegrate
from slam_app.imu.samples import ImuSamples, covered_without_gap, gap_free_since
from slam_app.types import ImuBatch, ImuNoise, Keyframe

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class LidarImu:
    """The IMU's noise and its pose in the lidar frame, and its samples on the lidar clock
    (more arrive through ``samples.append``)."""

    noise: ImuNoise
    T_lidar_imu: np.ndarray
    samples: ImuSamples = field(default_factory=ImuSamples)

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
    factors then."""

    def __init__(self, link: LidarImu, graph: PoseGraph, velocity_prior_sigma: float = 1.0,
                 init_window_s: float = 10.0, max_gap_s: float = 0.1) -> None:
        self.link = link
        self.graph = graph
        self.velocity_prior_sigma = velocity_prior_sigma
        self.init_window_s = init_window_s
        self.max_gap_s = max_gap_s
        self.first: int | None = None  # the chain's first keyframe (index), once it has started
        self.params: gtsam.PreintegrationCombinedParams | None = None
        self.gravity_world: np.ndarray | None = None
        self._first_velocity: np.ndarray | None = None  # the lidar's, odometry world, from the gravity fit
        self.factors = 0
        self.skipped = 0
        self._linked = 0  # keyframes already in the IMU chain
        self.steps: list[tuple[int, int, gtsam.PreintegratedCombinedMeasurements]] = []

    def _gravity(self, keyframes: list[Keyframe]) -> GravityFit | None:
        t0, t1 = keyframes[0].stamp, keyframes[-1].stamp
        if t1 - t0 < self.init_window_s or len(keyframes) < 6:
            return None
        imu = self.link.imu
        if not self.link.samples.covers(t0, t1):
            span = f"{imu.stamps[0]:.3f}-{imu.stamps[-1]:.3f} s" if len(imu) else "no samples"
            raise ValueError(f"IMU ({span}) does not cover the first {self.init_window_s} s of keyframes "
                             f"({t0:.3f}-{t1:.3f} s)")
        T_world_imu = [self.graph.pose(k.id) @ self.link.T_lidar_imu for k in keyframes]
        return gravity_from_positions(np.array([k.stamp for k in keyframes]), np.stack(T_world_imu), imu)

    def latest_bias(self, k: int) -> gtsam.imuBias.ConstantBias:
        """The bias estimate of keyframe ``k`` (the chain must have started)."""
        return self.graph.extra_value(B(k))

    def _make_params(self, gravity: np.ndarray) -> gtsam.PreintegrationCombinedParams:
        params = combined_params(self.link.noise, gravity_vector=gravity)
        params.setBodyPSensor(gtsam.Pose3(self.link.T_lidar_imu))
        log.info("lidar-inertial: gravity in the odometry world %s", np.round(gravity, 3).tolist())
        return params

    def _first_covered(self, keyframes: list[Keyframe]) -> int | None:
        """The first keyframe from which the samples run to the newest keyframe without a gap."""
        resumed = gap_free_since(self.link.imu.stamps, keyframes[-1].stamp, self.max_gap_s)
        if resumed is None:
            return None
        return next((k for k, keyframe in enumerate(keyframes) if keyframe.stamp >= resumed), None)

    def add(self, keyframes: list[Keyframe]) -> None:
        """Call after the graph got node ``keyframes[-1]`` (its current estimates are used)."""
        if self.params is None:
            first = self._first_covered(keyframes)
            if first is None:
                return
            fit = self._gravity(keyframes[first:])
            if fit is None:
                return
            if first:
                log.info("lidar-inertial: the IMU chain starts at keyframe %d (%.3f s); the %d before stay lidar-only",
                         first, keyframes[first].stamp, first)
            self.first = first
            self._linked = first
            self.gravity_world = fit.gravity
            self.params = self._make_params(fit.gravity)
            self._first_velocity = self._lidar_velocity(keyframes[first], fit.velocity)
        while self._linked < len(keyframes):
            self._link(keyframes, self._linked)
            self._linked += 1

    def _lidar_velocity(self, keyframe: Keyframe, v_world_imu: np.ndarray) -> np.ndarray:
        """The lidar's velocity (the graph's body: gtsam's ``body_P_sensor`` convention) from
        the IMU's, with the lever arm: ``v_lidar = v_imu + R_world_imu (omega x p_imu_lidar)``."""
        imu = self.link.imu
        i = int(np.clip(np.searchsorted(imu.stamps, keyframe.stamp), 0, len(imu) - 1))
        T_world_imu = self.graph.pose(keyframe.id) @ self.link.T_lidar_imu
        p_imu_lidar = np.linalg.inv(self.link.T_lidar_imu)[:3, 3]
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
        bias = self.graph.extra_value(B(k - 1))
        velocity = (self.graph.pose(k)[:3, 3] - self.graph.pose(k - 1)[:3, 3]) / dt
        if not covered_without_gap(imu.stamps, previous.stamp, current.stamp, self.max_gap_s):
            # no IMU over the step: keep the chain (velocity and bias random walk) without it
            self.skipped += 1
            log.warning("keyframes %d-%d: IMU does not cover %.3f-%.3f s; no IMU factor", k - 1, k,
                        previous.stamp, current.stamp)
            self.graph.add_factor("imu_gap", gtsam.BetweenFactorConstantBias(
                B(k - 1), B(k), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Isotropic.Sigma(6, 0.01)),
                {B(k): bias, V(k): velocity})
            self.graph.add_factor("imu_gap", gtsam.PriorFactorVector(
                V(k), velocity, gtsam.noiseModel.Isotropic.Sigma(3, self.velocity_prior_sigma)), {})
            return
        pim = preintegrate(imu, previous.stamp, current.stamp, bias, self.params)
        factor = gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim)
        self.graph.add_factor("imu", factor, {V(k): velocity, B(k): bias})
        self.steps.append((k - 1, k, pim))
        self.factors += 1

    def export_edges(self) -> list[Edge]:
        """The IMU factors as ``imu`` relative-pose edges from the graph's current estimate, with
        each step's velocity and bias uncertainty: from the joint marginals, or (when Cholesky
        calls this graph indeterminate: it needs QR) from iSAM2's per-variable marginals, or
        without it (logged)."""
        values = self.graph.values()
        return imu_edges(self.steps, values, self._velocity_bias_covariances(values))

    def _velocity_bias_covariances(self, values: gtsam.Values) -> dict[int, np.ndarray]:
        keyframes = [i for i, _, _ in self.steps]
        try:
            return velocity_bias_covariances(gtsam.Marginals(self.graph.full_graph(), values), keyframes)
        except RuntimeError:
            log.info("lidar-inertial: joint marginals indeterminate, using iSAM2's per-variable ones")
        out = {}
        for k in keyframes:
            velocity, bias = self.graph.marginal_covariance(V(k)), self.graph.marginal_covariance(B(k))
            if velocity is None or bias is None:
                log.warning("lidar-inertial: no marginals; imu edges without state uncertainty")
                return {}
            out[k] = block_diag(velocity, bias)
        return out
