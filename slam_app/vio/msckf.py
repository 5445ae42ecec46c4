"""Error-state EKF for camera + IMU (MSCKF): the IMU drives the prediction, feature tracks update
it through a sliding window of camera-pose clones, with no landmark in the state.

State: the IMU's attitude ``R_world_imu``, position, velocity, gyro and accelerometer biases (16
numbers with the attitude as a quaternion; a 15-element error state, the attitude's error on the
right, ``R = R_hat Exp(dtheta)``), then one clone (attitude, position: 6 error elements) of the
IMU pose at each of the last ``max_clones`` camera frames. The world is gravity-aligned, z up.

- **Prediction**: every IMU sample under zero-order hold, the first-order transition of the error
  state and the continuous noise densities turned into each sample's covariance.
- **Update**: a track that ends (not seen in the new frame), or that was seen in the clone about
  to leave the window, is triangulated from its clones' poses (linear, then Gauss-Newton on the
  reprojections), its reprojection residuals linearised in the clones and the point, and the
  point projected out (the left null space of the point's Jacobian, Mourikis and Roumeliotis
  2007). Each track is gated: the chi-square of its projected residual against its predicted
  covariance above ``gate_probability``'s quantile rejects it (counted). The accepted tracks
  make one update, compressed by QR when they outnumber the state.

Input is what :class:`slam_app.vio.estimator.VioEstimator` takes, so the two are swapped by
``vio.backend``: tracks per frame as landmark id -> ``(u, v)`` (normalised or pixel
coordinates, as the rig's ``K`` says) for a mono rig, ``(u_left, u_right, v)`` pixels for a
rectified stereo pair (both cameras' observations of a track update together).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache

import gtsam
import numpy as np
from scipy.stats import chi2

from slam_app.imu.preintegration import held_samples
from slam_app.imu.samples import covered_without_gap
from slam_app.types import ImuBatch
from slam_app.vio.estimator import CameraRig, latency_summary_ms

IMU_DIM = 15
CLONE_DIM = 6


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _skews(v: np.ndarray) -> np.ndarray:
    """(m, 3) -> (m, 3, 3) cross-product matrices."""
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return out


def _projection_jacobians(pc: np.ndarray) -> np.ndarray:
    """(m, 2, 3): d(x/z, y/z) / d(x, y, z) at camera-frame points (m, 3)."""
    inverse_z = 1.0 / pc[:, 2]
    J = np.zeros((len(pc), 2, 3))
    J[:, 0, 0] = J[:, 1, 1] = inverse_z
    J[:, 0, 2] = -pc[:, 0] * inverse_z**2
    J[:, 1, 2] = -pc[:, 1] * inverse_z**2
    return J


def _sample_noise(dt: float, rotation_variance: float, accel_variance: float, position_share: float,
                  gyro_walk_variance: float, accel_walk_variance: float) -> np.ndarray:
    """(15, 15) noise one interval ``dt`` adds to the IMU error state, from continuous densities
    (variances per second): the attitude's; the velocity's and position's from one unknown
    acceleration, with their covariance ``accel_variance dt^2 / 2`` and the position's variance
    ``position_share`` of ``accel_variance dt^3`` (1/4 under one sample's zero-order hold, 1/3 for
    an acceleration white over the interval); the biases' random walks."""
    Q = np.zeros((IMU_DIM, IMU_DIM))
    Q[0:3, 0:3] = np.eye(3) * rotation_variance * dt
    Q[3:6, 3:6] = np.eye(3) * position_share * accel_variance * dt**3
    Q[6:9, 6:9] = np.eye(3) * accel_variance * dt
    Q[3:6, 6:9] = Q[6:9, 3:6] = np.eye(3) * 0.5 * accel_variance * dt**2
    Q[9:12, 9:12] = np.eye(3) * gyro_walk_variance * dt
    Q[12:15, 12:15] = np.eye(3) * accel_walk_variance * dt
    return Q


@lru_cache(maxsize=256)
def _chi2_quantile(probability: float, dof: int) -> float:
    return float(chi2.ppf(probability, dof))


def _exp(phi: np.ndarray) -> np.ndarray:
    """SO(3) exponential (Rodrigues; its series near zero)."""
    angle = float(np.sqrt(phi @ phi))
    K = _skew(phi)
    if angle < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(angle) / angle * K + (1.0 - np.cos(angle)) / angle**2 * K @ K


@dataclass
class MsckfOptions:
    max_clones: int = 11  # camera-pose clones in the window (the newest included)
    min_track_frames: int = 3  # observations a track needs to update
    outlier_sigmas: float = 5.0  # an observation reprojecting farther than this from the track's point is dropped
    gate_probability: float = 0.95  # chi-square quantile of a track's projected residual
    min_parallax_deg: float = 1.0  # a track whose rays span less than this does not update (its depth is unknown)
    min_depth_m: float = 0.2  # a triangulated point nearer than this to any of its cameras is rejected
    max_depth_m: float = 60.0  # ... or farther
    triangulation_iterations: int = 5
    # standing still: the tracks' median motion since the last frame under this many measurement sigmas ...
    static_disparity_sigmas: float = 0.5
    # ... and every gyro sample since, less its bias, under this rate (rad/s) or 5 of its per-sample sigmas
    static_gyro_rad_s: float = 0.02
    zero_velocity_sigma: float = 0.01  # m/s: the velocity measurement standing still makes (chi-square gated)
    max_imu_gap_s: float = 0.1  # a longer gap between samples: the frame interval is predicted without the IMU
    gap_accel_sigma: float = 2.0  # m/s^2/sqrt(Hz): the unknown acceleration while the IMU is missing
    gap_gyro_sigma: float = 0.2  # rad/s/sqrt(Hz): the unknown rotation rate while the IMU is missing
    velocity_sigma: float = 0.1  # m/s, the first velocity's
    pose_sigmas: tuple[float, float] = (1e-3, 1e-3)  # rad, m: the first pose's
    bias_sigmas: tuple[float, float] = (2e-3, 0.1)  # rad/s, m/s^2: the first biases'


@dataclass
class _Clone:
    stamp: float
    R_world_imu: np.ndarray
    p_world_imu: np.ndarray


@dataclass(eq=False)
class _Track:
    observations: list[tuple[float, int, np.ndarray]] = field(default_factory=list)  # (clone stamp, camera, xy)


class MsckfEstimator:
    """The filter over one recording: ``initialize``, ``add_frame`` per camera frame, ``finish``,
    as :class:`slam_app.vio.estimator.VioEstimator` (``imu_params``: the IMU's noise densities
    and gravity; ``rig``: the cameras in the IMU frame, their calibration and the measurement
    sigma in the tracks' units)."""

    def __init__(self, imu_params: gtsam.PreintegrationCombinedParams, rig: CameraRig,
                 options: MsckfOptions | None = None) -> None:
        self.options = options or MsckfOptions()
        self.gyro_variance = float(np.mean(np.diag(imu_params.getGyroscopeCovariance())))
        self.accel_variance = float(np.mean(np.diag(imu_params.getAccelerometerCovariance())))
        self.gyro_walk_variance = float(np.mean(np.diag(imu_params.getBiasOmegaCovariance())))
        self.accel_walk_variance = float(np.mean(np.diag(imu_params.getBiasAccCovariance())))
        self.gravity = np.asarray(imu_params.n_gravity, dtype=np.float64)
        K = rig.K
        self.fx, self.fy, self.cx, self.cy = K.fx(), K.fy(), K.px(), K.py()
        self.T_imu_cams = tuple(np.asarray(T, dtype=np.float64) for T in rig.T_body_cams)
        self.sigma_normalised = rig.measurement_sigma / self.fx
        self.R = np.eye(3)
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.bg = np.zeros(3)
        self.ba = np.zeros(3)
        self.P = np.zeros((IMU_DIM, IMU_DIM))
        self.clones: list[_Clone] = []
        self.tracks: dict[int, _Track] = {}
        self.stamp: float | None = None
        self.stamps: list[float] = []
        self.poses: list[np.ndarray] = []
        self.latency_seconds: list[float] = []  # per frame: add_frame called -> its pose estimated
        self.updates = 0  # tracks that updated the state
        self.rejected = 0  # tracks the chi-square gate rejected
        self.untriangulated = 0  # tracks whose point did not triangulate (too little parallax, behind a camera)
        self.zero_velocity_updates = 0  # frames that found the platform standing still
        self.observations_dropped = 0  # single observations a track's triangulation found to be outliers
        self.imu_gap_frames: list[int] = []  # frames predicted without the IMU (a gap in its samples)
        self.zero_velocity_rejected = 0  # standing-still detections the velocity's own estimate refuted
        self.tracks_worn_out = 0  # tracks left with too few frames once their outlier observations were dropped

    # -- set-up ------------------------------------------------------------------------------

    def initialize(self, stamp: float, T_world_imu: np.ndarray, velocity: np.ndarray,
                   bias: gtsam.imuBias.ConstantBias, observations: dict[int, tuple[float, ...]]) -> None:
        o = self.options
        self.R = np.asarray(T_world_imu, dtype=np.float64)[:3, :3].copy()
        self.p = np.asarray(T_world_imu, dtype=np.float64)[:3, 3].copy()
        self.v = np.asarray(velocity, dtype=np.float64).copy()
        self.bg = np.asarray(bias.gyroscope(), dtype=np.float64).copy()
        self.ba = np.asarray(bias.accelerometer(), dtype=np.float64).copy()
        sigmas = np.concatenate([[o.pose_sigmas[0]] * 3, [o.pose_sigmas[1]] * 3, [o.velocity_sigma] * 3,
                                 [o.bias_sigmas[0]] * 3, [o.bias_sigmas[1]] * 3])
        self.P = np.diag(sigmas**2)
        self.stamp = float(stamp)
        self._add_clone(self.stamp)
        self._observe({landmark: self._normalised(measurement) for landmark, measurement in observations.items()})
        self._record(self.stamp)

    # -- per frame ---------------------------------------------------------------------------

    def add_frame(self, stamp: float, observations: dict[int, tuple[float, ...]], imu: ImuBatch,
                  motion_guess: np.ndarray | None = None) -> bool:
        """Predict to ``stamp`` with ``imu``, clone the pose there and update with the tracks
        that end or would lose their oldest clone. Every frame is estimated (True, as the
        smoother's keyframes); ``motion_guess`` is not needed (the IMU predicts)."""
        started = time.perf_counter()
        if self.stamp is None:
            raise RuntimeError("initialize the filter first")
        if stamp <= self.stamp:  # (as the smoother: a frame not after the last one is not estimated)
            return False
        previous_stamp = self.stamp
        held = self._predict(imu, self.stamp, float(stamp))
        self.stamp = float(stamp)
        self._add_clone(self.stamp)
        ended = [i for i in self.tracks if i not in observations]
        normalised = {landmark: self._normalised(measurement) for landmark, measurement in observations.items()}
        if self._standing_still(normalised, imu, held, previous_stamp):
            self._zero_velocity_update()
        self._observe(normalised)
        leaving = self.clones[0].stamp if len(self.clones) > self.options.max_clones else None
        if leaving is not None:
            ended += [i for i, t in self.tracks.items() if i not in ended and t.observations[0][0] == leaving]
        self._update([self.tracks.pop(i) for i in ended])
        if leaving is not None:
            self._drop_oldest_clone()
        self._record(self.stamp)
        self.latency_seconds.append(time.perf_counter() - started)
        return True

    def finish(self) -> tuple[np.ndarray, np.ndarray]:
        """Each frame's filtered ``T_world_imu`` (as estimated at that frame: a filter does not
        revise the past): stamps (N,), poses (N, 4, 4)."""
        return np.asarray(self.stamps), np.stack(self.poses)

    # -- prediction ----------------------------------------------------------------------------

    def _predict(self, imu: ImuBatch, t0: float, t1: float) -> list[int]:
        """Propagate the state and covariance from ``t0`` to ``t1``; the samples held over it
        (none where the IMU does not cover it: ``_coast``)."""
        if not covered_without_gap(imu.stamps, t0, t1, self.options.max_imu_gap_s):
            self._coast(t1 - t0)
            return []
        Phi = np.eye(IMU_DIM)
        Q = np.zeros((IMU_DIM, IMU_DIM))
        held = list(held_samples(imu, t0, t1))
        for i, dt in held:
            omega = imu.gyro[i] - self.bg
            accel = imu.accel[i] - self.ba
            R = self.R
            world_accel = R @ accel + self.gravity
            F = np.eye(IMU_DIM)
            F[0:3, 0:3] = _exp(-omega * dt)
            F[0:3, 9:12] = -np.eye(3) * dt
            Ra = R @ _skew(accel)
            F[3:6, 0:3] = -0.5 * Ra * dt * dt
            F[3:6, 6:9] = np.eye(3) * dt
            F[3:6, 12:15] = -0.5 * R * dt * dt
            F[6:9, 0:3] = -Ra * dt
            F[6:9, 12:15] = -R * dt
            Phi = F @ Phi
            Q = F @ Q @ F.T + _sample_noise(dt, self.gyro_variance, self.accel_variance, 0.25,
                                            self.gyro_walk_variance, self.accel_walk_variance)
            self.p = self.p + self.v * dt + 0.5 * world_accel * dt * dt
            self.v = self.v + world_accel * dt
            self.R = R @ _exp(omega * dt)
        self._propagate_covariance(Phi, Q)
        return [i for i, _ in held]

    def _propagate_covariance(self, Phi: np.ndarray, Q: np.ndarray) -> None:
        """``P`` after the IMU state's transition ``Phi`` and noise ``Q`` (the clones stand still)."""
        P = self.P
        P[:IMU_DIM, :IMU_DIM] = Phi @ P[:IMU_DIM, :IMU_DIM] @ Phi.T + Q
        P[:IMU_DIM, IMU_DIM:] = Phi @ P[:IMU_DIM, IMU_DIM:]
        P[IMU_DIM:, :IMU_DIM] = P[:IMU_DIM, IMU_DIM:].T
        self.P = 0.5 * (P + P.T)

    def _coast(self, dt: float) -> None:
        """A frame interval the IMU does not cover (a gap in its samples): constant velocity and
        attitude, their uncertainty growing at ``gap_accel_sigma`` / ``gap_gyro_sigma`` and the
        biases' at their random walks; the camera's updates carry the state across."""
        o = self.options
        Phi = np.eye(IMU_DIM)
        Phi[3:6, 6:9] = np.eye(3) * dt
        Q = _sample_noise(dt, o.gap_gyro_sigma**2, o.gap_accel_sigma**2, 1.0 / 3.0,
                          self.gyro_walk_variance, self.accel_walk_variance)
        self.p = self.p + self.v * dt
        self._propagate_covariance(Phi, Q)
        self.imu_gap_frames.append(len(self.stamps))

    # -- the window ------------------------------------------------------------------------------

    def _add_clone(self, stamp: float) -> None:
        dim = self.P.shape[0]
        J = np.zeros((CLONE_DIM, dim))
        J[:, :CLONE_DIM] = np.eye(CLONE_DIM)  # the clone copies the attitude and position errors
        P = np.zeros((dim + CLONE_DIM, dim + CLONE_DIM))
        P[:dim, :dim] = self.P
        P[dim:, :dim] = J @ self.P
        P[:dim, dim:] = P[dim:, :dim].T
        P[dim:, dim:] = J @ self.P @ J.T
        self.P = P
        self.clones.append(_Clone(stamp, self.R.copy(), self.p.copy()))

    def _drop_oldest_clone(self) -> None:
        keep = np.r_[0:IMU_DIM, IMU_DIM + CLONE_DIM:self.P.shape[0]]
        self.P = self.P[np.ix_(keep, keep)]
        # no track is left with an observation there: a track holds consecutive frames (one
        # not seen ends), and those that began at the leaving clone made their update already
        self.clones.pop(0)

    def _observe(self, normalised: dict[int, list[np.ndarray]]) -> None:
        """The newest clone's observations (``_normalised``, per camera) onto their tracks."""
        stamp = self.clones[-1].stamp
        for landmark, views in normalised.items():
            track = self.tracks.setdefault(landmark, _Track())
            for camera, xy in enumerate(views):
                track.observations.append((stamp, camera, xy))

    def _normalised(self, measurement: tuple[float, ...]) -> list[np.ndarray]:
        if len(measurement) == 2:
            u, v = measurement
            return [np.array([(u - self.cx) / self.fx, (v - self.cy) / self.fy])]
        u_left, u_right, v = measurement
        y = (v - self.cy) / self.fy
        return [np.array([(u_left - self.cx) / self.fx, y]), np.array([(u_right - self.cx) / self.fx, y])]

    def _record(self, stamp: float) -> None:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.p
        self.stamps.append(stamp)
        self.poses.append(T)

    # -- update ----------------------------------------------------------------------------------

    def _standing_still(self, normalised: dict[int, list[np.ndarray]], imu: ImuBatch, samples: list[int],
                        since: float) -> bool:
        """Whether the tracks seen in the last frame and this one moved less than
        ``static_disparity_sigmas`` measurement sigmas (median, the first camera) and the gyro,
        less its bias, turned slower than ``static_gyro_rad_s`` (or 5 of its per-sample sigmas)
        at every sample ``samples`` held in between."""
        o = self.options
        if not samples:
            return False
        spacing = np.diff(imu.stamps[samples[0]:samples[-1] + 1])
        sample_sigma = np.sqrt(self.gyro_variance / float(np.median(spacing))) if spacing.size else 0.0
        if np.linalg.norm(imu.gyro[samples] - self.bg, axis=1).max() >= max(o.static_gyro_rad_s, 5 * sample_sigma):
            return False
        moved = []
        for landmark, views in normalised.items():
            track = self.tracks.get(landmark)
            if track is None or track.observations[-1][0] != since:
                continue
            last = next(xy for stamp, camera, xy in reversed(track.observations) if camera == 0)
            moved.append(np.linalg.norm(views[0] - last))
        return len(moved) >= 10 and float(np.median(moved)) < o.static_disparity_sigmas * self.sigma_normalised

    def _zero_velocity_update(self) -> None:
        """Standing still: the velocity is zero (``zero_velocity_sigma``)."""
        H = np.zeros((3, self.P.shape[0]))
        H[:, 6:9] = np.eye(3)
        variance = self.options.zero_velocity_sigma**2
        S = H @ self.P @ H.T + variance * np.eye(3)
        if float(self.v @ np.linalg.solve(S, self.v)) > _chi2_quantile(self.options.gate_probability, 3):
            self.zero_velocity_rejected += 1  # the filter is sure it moves: slow motion, not standing still
            return
        self._correct(-self.v, H, variance, S)
        self.zero_velocity_updates += 1

    def _views(self, track: _Track) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per observation (m): its clone's index, the camera's ``R_world_cam`` (m, 3, 3) and
        ``p_world_cam`` (m, 3), and the observation (m, 2)."""
        index = {c.stamp: k for k, c in enumerate(self.clones)}
        clones = np.array([index[stamp] for stamp, _, _ in track.observations])
        cameras = [camera for _, camera, _ in track.observations]
        R_world_imu = np.stack([self.clones[k].R_world_imu for k in clones])
        p_world_imu = np.stack([self.clones[k].p_world_imu for k in clones])
        R_imu_cam = np.stack([self.T_imu_cams[c][:3, :3] for c in cameras])
        p_imu_cam = np.stack([self.T_imu_cams[c][:3, 3] for c in cameras])
        R_world_cam = R_world_imu @ R_imu_cam
        p_world_cam = p_world_imu + np.einsum("mij,mj->mi", R_world_imu, p_imu_cam)
        return clones, R_world_cam, p_world_cam, np.stack([xy for _, _, xy in track.observations])

    @staticmethod
    def _in_cameras(point: np.ndarray, R_world_cam: np.ndarray, p_world_cam: np.ndarray) -> np.ndarray:
        return np.einsum("mji,mj->mi", R_world_cam, point - p_world_cam)

    def _triangulate(self, R_world_cam: np.ndarray, p_world_cam: np.ndarray, xy: np.ndarray) -> np.ndarray | None:
        """The point in the world from the observations (least squares of the rays, then
        Gauss-Newton on the normalised reprojections); None where the rays span less than
        ``min_parallax_deg`` or the point falls outside the depths."""
        o = self.options
        rays = np.einsum("mij,mj->mi", R_world_cam, np.column_stack([xy, np.ones(len(xy))]))
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        if np.degrees(np.arccos(np.clip((rays @ rays.T).min(), -1.0, 1.0))) < o.min_parallax_deg:
            return None
        M = np.eye(3) - rays[:, :, None] * rays[:, None, :]
        point = np.linalg.solve(M.sum(axis=0), np.einsum("mij,mj->i", M, p_world_cam))
        for _ in range(o.triangulation_iterations):
            pc = self._in_cameras(point, R_world_cam, p_world_cam)
            if (pc[:, 2] <= 1e-6).any():
                return None
            J = _projection_jacobians(pc) @ R_world_cam.transpose(0, 2, 1)  # (m, 2, 3)
            r = (xy - pc[:, :2] / pc[:, 2:3]).reshape(-1)
            J = J.reshape(-1, 3)
            step = np.linalg.solve(J.T @ J + 1e-9 * np.eye(3), J.T @ r)
            point = point + step
            if np.linalg.norm(step) < 1e-6 * max(np.linalg.norm(point), 1.0):
                break
        depth = self._in_cameras(point, R_world_cam, p_world_cam)[:, 2]
        if not ((o.min_depth_m <= depth) & (depth <= o.max_depth_m)).all():
            return None
        return point

    def _track_rows(self, track: _Track) -> tuple[np.ndarray, np.ndarray] | None:
        """The track's residual and Jacobian in the whole error state with the point projected
        out, or None (too few observations, no triangulation). An observation reprojecting
        beyond ``outlier_sigmas`` from the point is dropped (the worst first) and the point
        triangulated again."""
        o = self.options
        dropped = False
        while True:
            if len({stamp for stamp, _, _ in track.observations}) < o.min_track_frames:
                self.tracks_worn_out += dropped
                return None
            clones, R_world_cam, p_world_cam, xy = self._views(track)
            point = self._triangulate(R_world_cam, p_world_cam, xy)
            if point is None:
                self.untriangulated += 1
                return None
            pc = self._in_cameras(point, R_world_cam, p_world_cam)
            errors = np.linalg.norm(xy - pc[:, :2] / pc[:, 2:3], axis=1)
            worst = int(np.argmax(errors))
            if errors[worst] <= o.outlier_sigmas * self.sigma_normalised:
                break
            del track.observations[worst]  # one bad observation (a tracker's slip) need not cost the track
            self.observations_dropped += 1
            dropped = True
        m = len(track.observations)
        R_world_imu = np.stack([self.clones[k].R_world_imu for k in clones])
        p_world_imu = np.stack([self.clones[k].p_world_imu for k in clones])
        point_imu = np.einsum("mji,mj->mi", R_world_imu, point - p_world_imu)
        R_cam_imu = (R_world_imu.transpose(0, 2, 1) @ R_world_cam).transpose(0, 2, 1)
        Jp = _projection_jacobians(pc)  # (m, 2, 3)
        J_point = Jp @ R_world_cam.transpose(0, 2, 1)  # d(obs) / d(point in the world)
        J_attitude = Jp @ R_cam_imu @ _skews(point_imu)
        H_x = np.zeros((2 * m, self.P.shape[0]))
        rows = np.arange(2 * m).reshape(m, 2)
        columns = IMU_DIM + CLONE_DIM * clones
        for j in range(3):
            H_x[rows, (columns + j)[:, None]] = J_attitude[:, :, j]
            H_x[rows, (columns + 3 + j)[:, None]] = -J_point[:, :, j]
        H_f = J_point.reshape(-1, 3)
        r = (xy - pc[:, :2] / pc[:, 2:3]).reshape(-1)
        Q, _ = np.linalg.qr(H_f, mode="complete")
        null = Q[:, 3:]
        return null.T @ r, null.T @ H_x

    def _update(self, tracks: list[_Track]) -> None:
        residuals, jacobians = [], []
        noise = self.sigma_normalised**2
        for track in tracks:
            rows = self._track_rows(track)
            if rows is None:
                continue
            r, H = rows
            S = H @ self.P @ H.T + noise * np.eye(len(r))
            if float(r @ np.linalg.solve(S, r)) > _chi2_quantile(self.options.gate_probability, len(r)):
                self.rejected += 1
                continue
            residuals.append(r)
            jacobians.append(H)
            self.updates += 1
        if not residuals:
            return
        r, H = np.concatenate(residuals), np.vstack(jacobians)
        if H.shape[0] > H.shape[1]:  # compress: the same information in as many rows as the state
            Q, T = np.linalg.qr(H, mode="reduced")
            r, H = Q.T @ r, T
        self._correct(r, H, noise)

    def _correct(self, r: np.ndarray, H: np.ndarray, variance: float, S: np.ndarray | None = None) -> None:
        """The EKF update by residual ``r`` with Jacobian ``H`` and isotropic measurement
        ``variance`` (``S``: its innovation covariance, when the caller has it): Joseph form,
        then the correction injected into the state and the clones."""
        if S is None:
            S = H @ self.P @ H.T + variance * np.eye(len(r))
        K = np.linalg.solve(S, H @ self.P).T
        I_KH = np.eye(self.P.shape[0]) - K @ H
        self.P = I_KH @ self.P @ I_KH.T + variance * K @ K.T
        self.P = 0.5 * (self.P + self.P.T)
        self._inject(K @ r)

    def _inject(self, dx: np.ndarray) -> None:
        self.R = self.R @ _exp(dx[0:3])
        self.p = self.p + dx[3:6]
        self.v = self.v + dx[6:9]
        self.bg = self.bg + dx[9:12]
        self.ba = self.ba + dx[12:15]
        for k, clone in enumerate(self.clones):
            column = IMU_DIM + CLONE_DIM * k
            clone.R_world_imu = clone.R_world_imu @ _exp(dx[column:column + 3])
            clone.p_world_imu = clone.p_world_imu + dx[column + 3:column + 6]


def msckf_summary(estimator: MsckfEstimator) -> dict:
    """metrics.json's ``vio`` entries for the filter: tracks used, gated out and not
    triangulated; per-frame latency (measurement in -> pose out)."""
    return {"backend": "ekf", "frames": len(estimator.stamps), "max_clones": estimator.options.max_clones,
            "tracks_used": estimator.updates, "tracks_rejected": estimator.rejected,
            "tracks_not_triangulated": estimator.untriangulated,
            "observations_dropped": estimator.observations_dropped,
            "tracks_worn_out_by_outliers": estimator.tracks_worn_out,
            "zero_velocity_rejected": estimator.zero_velocity_rejected,
            "zero_velocity_updates": estimator.zero_velocity_updates,
            "imu_gap_frames": list(estimator.imu_gap_frames),
            "latency_ms": latency_summary_ms(estimator.latency_seconds)}
