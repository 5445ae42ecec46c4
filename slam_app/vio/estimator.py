"""Keyframe visual-inertial smoother: CombinedImuFactor between keyframes and structureless
(smart) projection factors for feature tracks, in iSAM2 over the whole history
(``backend="full"``) or gtsam's incremental fixed-lag smoother over the last ``lag_s`` seconds
(``backend="fixed_lag"``, see ``slam_app.vio.smoothers``).

Input is feature tracks per frame, so that recorded tracks and a camera front-end go through
the same door: landmark id -> ``(u, v)`` for a mono rig (normalised or pixel coordinates, as
the rig's calibration says), ``(u_left, u_right, v)`` pixels for a rectified stereo rig. Mono
tracks use ``SmartProjectionPoseFactor``; stereo tracks use ``SmartProjectionRigFactor`` with
both cameras of the rig (gtsam's Python wrapper has no smart *stereo* factor; the rig factor
triangulates from both views and stays structureless). A track's smart factor enters
iSAM2 once it has ``min_track_keyframes`` observations and is replaced (remove + add) at every
keyframe that sees it again; a track longer than ``max_track_keyframes`` starts over.

The fixed-lag window cannot marginalise smart factors (``slam_app.vio.smoothers``). Just before
a keyframe leaves it, each smart factor on that keyframe either becomes an explicit landmark
with one projection factor per observation (``window_tracks="landmarks"``,
``slam_app.vio.landmarks``: then marginalised with the keyframes, nothing the camera saw is
lost) or is rebuilt without the leaving keyframes (``"trim"``: those observations are dropped).
A smart factor whose point does not triangulate at that moment (degenerate, an outlier) is
trimmed in either mode. With the IMU, the window does not slide until the newest velocity is
determined (``observable_velocity_sigma``): at a static start, vision has no parallax and
marginalising then would freeze an unobservable state.

Each keyframe's latency (``add_frame`` called -> its pose estimated) is in ``latency_seconds``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from slam_app.graph import Edge, imu_edges, marginal_edges, velocity_bias_covariances
from slam_app.imu.preintegration import bias_prior_noise, bias_walk_noise, preintegrate
from slam_app.imu.samples import covered_without_gap
from slam_app.types import ImuBatch
from slam_app.vio.landmarks import LandmarkFactors
from slam_app.vio.smoothers import FixedLagSmoother, FullSmoother, Smoother

log = logging.getLogger(__name__)


def _very_weak_pose_prior(k: int, pose: gtsam.Pose3) -> gtsam.PriorFactorPose3:
    """1 rad, 10 m at ``pose``: keyframe ``k`` numerically determined where only vision ties it."""
    return gtsam.PriorFactorPose3(X(k), pose, gtsam.noiseModel.Diagonal.Sigmas(np.array([1.0] * 3 + [10.0] * 3)))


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
    # an IMU gap longer than this (s) inside a keyframe step: no IMU factor there, the camera
    # carries the step (the biases random-walk across it, the velocity held by gap_velocity_sigma)
    max_imu_gap_s: float = 0.1
    gap_velocity_sigma: float = 1.0  # m/s: the prior on the velocity after an IMU gap (constant velocity)
    pose_prior_sigmas: tuple[float, float] = (1e-3, 1e-3)  # rad, m
    # iSAM2 factorization. QR copes with the IMU chain's bias random-walk information (~1e10)
    # that Cholesky calls indeterminate on EuRoC mono; with stereo rig factors (HESSIAN mode) it
    # is the other way round when the IMU is on (KITTI 00): measured, see bench/vio_kitti_stereo.py
    factorization: str = "QR"
    final_batch: bool = False  # batch LM over the whole graph at the end (full backend only)
    backend: str = "full"  # "full": iSAM2 over every keyframe; "fixed_lag": the last lag_s seconds
    lag_s: float = 4.0  # fixed-lag window (seconds of keyframes kept)
    marginalise_step_s: float = 1.0  # fixed lag: marginalise this many seconds at a time (0: every keyframe)
    # fixed lag: a smart factor about to lose its first keyframe becomes a landmark with projection
    # factors ("landmarks": marginalised with the keyframes, nothing lost; for mono tracks) or
    # drops its observations of the keyframes leaving ("trim": cheaper where a track has depth
    # from each observation, a stereo rig, and many tracks make landmark marginals dense)
    window_tracks: str = "landmarks"
    # fixed lag with the IMU: nothing is marginalised until the newest velocity's marginal sigma
    # (m/s, each axis) is below this, i.e. until vision has made the state observable
    observable_velocity_sigma: float = 0.02

    def __post_init__(self) -> None:
        if self.backend not in ("full", "fixed_lag"):
            raise ValueError(f"unknown VIO backend {self.backend!r}: full or fixed_lag")
        if self.window_tracks not in ("landmarks", "trim"):
            raise ValueError(f"unknown window_tracks {self.window_tracks!r}: landmarks or trim")
        if self.backend == "fixed_lag" and self.final_batch:
            raise ValueError("final_batch needs the whole graph: it is for the full backend")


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

    @property
    def baseline_m(self) -> float:
        """A rectified stereo pair's baseline: the right camera along the left one's x."""
        return float((np.linalg.inv(self.T_body_cams[0]) @ self.T_body_cams[1])[0, 3])


@dataclass(eq=False)
class _Track:
    observations: list[tuple[int, np.ndarray]] = field(default_factory=list)
    factor_index: int | None = None  # slot of its smart factor in iSAM2, once added
    key: int | None = None  # fixed lag: its landmark, once the smart factor became one


class VioEstimator:
    """Smoother over keyframes X(k) (T_world_imu), V(k), B(k): every keyframe, or a window."""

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
        self.smoother: Smoother
        if self.options.backend == "fixed_lag":
            self.smoother = FixedLagSmoother(isam_params, self.options.lag_s, self.options.marginalise_step_s)
            if self.options.use_imu:
                self.smoother.hold()
        else:
            self.smoother = FullSmoother(isam_params)
        self.tracks: dict[int, _Track] = {}
        self._ended: list[_Track] = []  # fixed lag: ended tracks whose smart factor is in the window
        self._landmarks = LandmarkFactors(rig, prior_sigma_m=self.options.landmark_distance_threshold_m)
        self.stamps: list[float] = []
        self.frame_count = 0
        self.latency_seconds: list[float] = []  # per keyframe: add_frame called -> its pose out
        # fixed lag: per keyframe, its pose's 6x6 marginal covariance (gtsam's rotation, then
        # translation) when it first became the window's oldest state
        self.oldest_pose_covariances: dict[int, np.ndarray] = {}
        # spent on those marginals and on the held start's velocity marginals (after each
        # keyframe's pose is out: not in latency_seconds)
        self.marginal_seconds = 0.0
        self._first_kept = 0  # fixed lag: the window's oldest keyframe
        # fixed lag: the keyframe from which the window slides (0 without the IMU: no wait); None
        # while the state is not yet observable
        self.sliding_from: int | None = None if self.options.use_imu else 0
        self.window_keyframes_max = 1  # fixed lag: the most keyframes the window held after an update
        self.dropped_observations = 0  # fixed lag: observations taken off factors at the window's end
        self._smoothed = gtsam.Values()  # fixed lag: X / V / B of each keyframe as it left the window
        self._state: gtsam.NavState | None = None
        self._previous_pose: gtsam.Pose3 | None = None  # keyframe before the last (constant velocity)
        self._bias = gtsam.imuBias.ConstantBias()
        self._imu_steps: list[tuple[int, int, gtsam.PreintegratedCombinedMeasurements]] = []
        self.imu_gap_keyframes: list[int] = []  # keyframes whose step from the one before had no IMU factor
        self.final_graph: gtsam.NonlinearFactorGraph | None = None  # set by finish()
        self.final_estimate: gtsam.Values | None = None

    def initialize(self, stamp: float, T_world_imu: np.ndarray, velocity: np.ndarray,
                   bias: gtsam.imuBias.ConstantBias, observations: dict[int, tuple[float, ...]] | None = None) -> None:
        """Keyframe 0 at ``stamp`` with its prior; ``observations``: the first frame's tracks,
        which join the smart factors of the frames that see the same landmarks."""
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
        self.smoother.update(graph, values, {key: stamp for key in values.keys()}, [])
        if self.options.use_vision:
            for landmark, uv in (observations or {}).items():
                self.tracks[landmark] = _Track([(0, np.asarray(uv, float))])
        self.stamps = [stamp]
        self._state = gtsam.NavState(pose, velocity)
        self._bias = bias

    def add_frame(self, stamp: float, observations: dict[int, tuple[float, ...]], imu: ImuBatch | None,
                  T_prev_body_guess: np.ndarray | None = None) -> bool:
        """One camera frame; returns True when it became a keyframe.

        ``T_prev_body_guess`` (optional) is a motion guess from the previous keyframe's body frame
        to this one (e.g. stereo PnP); it replaces the IMU prediction as the initial value.
        Without a guess and without the IMU the prediction is constant velocity."""
        received = time.perf_counter()
        self.frame_count += 1
        if (self.frame_count - 1) % self.options.keyframe_every != 0 or stamp <= self.stamps[-1]:
            return False
        if imu is None and self.options.use_imu:
            raise ValueError("use_imu is set but no IMU samples were given")
        k = len(self.stamps)
        first_kept = self.smoother.first_kept(self.stamps, stamp)
        if first_kept > 0 and k - first_kept + 1 < max(self.options.min_track_keyframes, 2):
            raise ValueError(f"the fixed-lag window of {self.options.lag_s} s would hold {k - first_kept + 1} "
                             f"keyframe(s) at {stamp:.3f} s (the last keyframe was at {self.stamps[-1]:.3f} s): "
                             f"at least {max(self.options.min_track_keyframes, 2)} are needed")
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        imu_gap = (imu is not None and self.options.use_imu
                   and not covered_without_gap(imu.stamps, self.stamps[-1], stamp, self.options.max_imu_gap_s))
        pim = (preintegrate(imu, self.stamps[-1], stamp, self._bias, self.params)
               if imu is not None and not imu_gap else None)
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
        if imu_gap:
            values.insert(V(k), predicted.velocity())
            values.insert(B(k), self._bias)
            self._bridge_imu_gap(graph, k, stamp - self.stamps[-1], predicted)
        elif self.options.use_imu:
            values.insert(V(k), predicted.velocity())
            values.insert(B(k), self._bias)
            graph.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim))
            self._imu_steps.append((k - 1, k, pim))
        else:
            # vision only (poses only): a very weak pose prior at the predicted guess fixes
            # monocular gauge and scale numerically only
            graph.add(_very_weak_pose_prior(k, predicted.pose()))
        self.stamps.append(stamp)
        remove: list[int] = []
        emitted: list[tuple[_Track, int]] = []  # smart factors added, with their place in graph
        new_stamps: dict[int, float] = {}
        if first_kept > self._first_kept:
            self._record_states(range(self._first_kept, first_kept))
            self._first_kept = first_kept
        if self.options.use_vision:
            for landmark in list(self.tracks):  # tracks that ended: their last factor stays as it is
                if landmark not in observations:
                    track = self.tracks.pop(landmark)
                    if self.smoother.marginalises and track.factor_index is not None:
                        self._ended.append(track)
            if first_kept > 0:
                self._leave_window(first_kept, graph, values, new_stamps, remove, emitted)
            for landmark, uv in observations.items():
                track = self.tracks.setdefault(landmark, _Track())
                if track.key is not None:  # a landmark already: one more projection factor
                    graph.add(self._landmarks.factor(k, track.key, np.asarray(uv, float)))
                    new_stamps[track.key] = stamp
                    continue
                track.observations.append((k, np.asarray(uv, float)))
                if len(track.observations) >= self.options.min_track_keyframes:
                    # replace the track's smart factor with one holding every observation so far
                    if track.factor_index is not None:
                        remove.append(track.factor_index)
                    emitted.append((track, graph.size()))
                    self._emit(track, graph)
                if len(track.observations) >= self.options.max_track_keyframes:
                    del self.tracks[landmark]  # start a new track for this landmark
                    if self.smoother.marginalises:
                        self._ended.append(track)
        new_stamps.update({key: stamp for key in values.keys() if key not in new_stamps})
        new_indices = self.smoother.update(graph, values, new_stamps, remove)
        for track, place in emitted:
            track.factor_index = new_indices[place]
        pose = self.smoother.pose(X(k))
        self._previous_pose = self._state.pose()
        if self.options.use_imu:
            self._state = gtsam.NavState(pose, self.smoother.vector(V(k)))
            self._bias = self.smoother.bias(B(k))
        else:
            self._state = gtsam.NavState(pose, predicted.velocity())
        self.latency_seconds.append(time.perf_counter() - received)
        if self.smoother.marginalises:
            self.window_keyframes_max = max(self.window_keyframes_max, k - first_kept + 1)
            self._record_oldest_marginal(first_kept)
            if self.smoother.holding:
                self._release_when_observable(k)
        return True

    def _bridge_imu_gap(self, graph: gtsam.NonlinearFactorGraph, k: int, dt: float, predicted: gtsam.NavState
                        ) -> None:
        """Keyframe step ``k - 1 -> k`` without IMU factor (a gap in the samples): the biases
        random-walk over it as the IMU's densities say, the velocity gets a weak prior at the
        constant-velocity guess and the pose the vision-only ablation's very weak one; the
        camera's tracks carry the step."""
        graph.add(gtsam.BetweenFactorConstantBias(B(k - 1), B(k), gtsam.imuBias.ConstantBias(),
                                                  bias_walk_noise(self.params, dt)))
        graph.add(gtsam.PriorFactorVector(V(k), predicted.velocity(),
                                          gtsam.noiseModel.Isotropic.Sigma(3, self.options.gap_velocity_sigma)))
        graph.add(_very_weak_pose_prior(k, predicted.pose()))
        self.imu_gap_keyframes.append(k)

    def window_keyframes(self) -> range:
        """The keyframes the smoother holds now (all of them for the full backend)."""
        return range(self._first_kept, len(self.stamps))

    def smart_factor_slots(self) -> list[int]:
        """The smoother's factor slots that hold this estimator's smart factors (live tracks and,
        with the fixed lag, ended tracks whose factor is still in the window)."""
        tracks = [*self.tracks.values(), *self._ended]
        return sorted(t.factor_index for t in tracks if t.factor_index is not None)

    @property
    def landmarks_made(self) -> int:
        """Fixed lag: smart factors turned into landmarks so far."""
        return self._landmarks.made

    def _release_when_observable(self, k: int) -> None:
        """Fixed lag: the window starts sliding once the newest velocity is determined."""
        covariance = self._timed_marginal(V(k))  # None: indeterminate, not determined yet
        sigma = float("inf") if covariance is None else float(np.sqrt(np.diag(covariance)).max())
        if sigma < self.options.observable_velocity_sigma:
            log.info("fixed-lag VIO: state observable at keyframe %d (%.2f s, velocity sigma %.3f m/s): "
                     "the window slides from here", k, self.stamps[-1] - self.stamps[0], sigma)
            self.sliding_from = k
            self.smoother.release()

    def _leave_window(self, first_kept: int, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                      stamps: dict[int, float], remove: list[int], emitted: list[tuple[_Track, int]]) -> None:
        """Before the keyframes ahead of ``first_kept`` are marginalised by this update, every
        smart factor on one of them is removed. With ``window_tracks="landmarks"`` its track
        becomes a landmark at the factor's triangulated point, one projection factor per
        observation (``slam_app.vio.landmarks``), stamped with its last observation's keyframe
        or, for an ended track, the window's oldest kept one. Otherwise (``"trim"``, or a point
        that does not triangulate: degenerate, an outlier, behind a camera) the track keeps
        only its observations in the window: a live one is re-added with its new observation,
        an ended one now, if it has enough left. A track too short for a factor is trimmed too."""
        factors = self.smoother.factors()
        window = gtsam.Values()  # the poses the smart factors' points are triangulated from
        for track in self.tracks.values():
            if track.key is None and track.observations[0][0] < first_kept:
                self._take_off_window(track, first_kept, factors, window, graph, values, stamps, remove)
        ended, self._ended = self._ended, []
        for track in ended:
            if track.observations[0][0] >= first_kept:
                self._ended.append(track)  # wholly inside the window
            elif (not self._take_off_window(track, first_kept, factors, window, graph, values, stamps, remove)
                  and len(track.observations) >= self.options.min_track_keyframes):
                emitted.append((track, graph.size()))
                self._emit(track, graph)
                self._ended.append(track)

    def _take_off_window(self, track: _Track, first_kept: int, factors: gtsam.NonlinearFactorGraph,
                         window: gtsam.Values, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                         stamps: dict[int, float], remove: list[int]) -> bool:
        """One track of ``_leave_window``; True when it became a landmark, False when trimmed."""
        point = None
        if track.factor_index is not None:
            if self.options.window_tracks == "landmarks":
                factor = factors.at(track.factor_index)
                for key in factor.keys():
                    if not window.exists(key):
                        window.insert(key, self.smoother.pose(key))
                triangulated = factor.point(window)
                point = triangulated.get() if triangulated.valid() else None
            remove.append(track.factor_index)
            track.factor_index = None
        if point is None:
            kept = [(j, uv) for j, uv in track.observations if j >= first_kept]
            self.dropped_observations += len(track.observations) - len(kept)
            track.observations = kept
            return False
        track.key = self._landmarks.new_key()
        values.insert(track.key, point)
        graph.add(self._landmarks.weak_prior(track.key, point))
        stamps[track.key] = max(self.stamps[track.observations[-1][0]], self.stamps[first_kept])
        for j, uv in track.observations:
            graph.add(self._landmarks.factor(j, track.key, uv))
        track.observations = []
        return True

    def _record_states(self, keyframes: range) -> None:
        """Keeps these keyframes' current state: called for the ones this update will
        marginalise (their fixed-lag smoothed estimate) and, at the end, for the window's."""
        for j in keyframes:
            self._smoothed.insert_or_assign(X(j), self.smoother.pose(X(j)))
            if self.options.use_imu:
                self._smoothed.insert_or_assign(V(j), self.smoother.vector(V(j)))
                self._smoothed.insert_or_assign(B(j), self.smoother.bias(B(j)))

    def _record_oldest_marginal(self, first_kept: int) -> None:
        """The pose marginal of the window's oldest state, once per state (when it became the
        oldest: with a marginalisation step, once a step)."""
        if first_kept in self.oldest_pose_covariances:
            return
        covariance = self._timed_marginal(X(first_kept))
        if covariance is not None:  # None: indeterminate, left out
            self.oldest_pose_covariances[first_kept] = covariance

    def _timed_marginal(self, key: int) -> np.ndarray | None:
        """The smoother's marginal covariance of ``key`` (None where gtsam calls it
        indeterminate), its time added to ``marginal_seconds``."""
        started = time.perf_counter()
        try:
            return np.asarray(self.smoother.marginal_covariance(key))
        except RuntimeError as exc:
            log.debug("no marginal for %s: %s", gtsam.DefaultKeyFormatter(key), str(exc).strip().splitlines()[0])
            return None
        finally:
            self.marginal_seconds += time.perf_counter() - started

    def _emit(self, track: _Track, graph: gtsam.NonlinearFactorGraph) -> None:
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
        """Returns keyframe stamps (N,) and T_world_imu (N, 4, 4). Full backend: the iSAM2
        estimate, with ``final_batch`` refined by batch Levenberg-Marquardt over the whole graph
        (iSAM2 takes one Gauss-Newton step per keyframe). Fixed lag: each keyframe's estimate
        just before it was marginalised (the window at the end: its final estimate)."""
        if self.smoother.marginalises:
            return self._finish_window()
        self.smoother.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {}, [])
        estimate = self.smoother.estimate()
        factors = self.smoother.factors()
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

    def _finish_window(self) -> tuple[np.ndarray, np.ndarray]:
        """Fixed lag: each keyframe's last estimate while in the window (the window at the end
        included); ``final_estimate`` holds them, ``final_graph`` stays None (the factors of
        marginalised keyframes are gone)."""
        k = len(self.stamps) - 1
        self._record_states(range(self._first_kept, k + 1))
        self.final_estimate = self._smoothed
        poses = np.stack([self._smoothed.atPose3(X(j)).matrix() for j in range(k + 1)])
        return np.asarray(self.stamps), poses

    def export_edges(self) -> list[Edge]:
        """After ``finish``: the smoother as pose-graph edges between consecutive keyframes
        (T_world_imu nodes): kind ``imu`` (each IMU factor's predicted motion from the estimated
        state, with the preintegration noise and the velocity / bias marginals) and kind ``vio``
        (the estimated motion with the information of the whole smoother's joint marginal). When
        gtsam cannot compute the marginals, and with the fixed-lag backend: imu edges with the
        preintegration noise only, no vio edges (a warning where the marginals failed)."""
        if self.final_estimate is None:
            raise RuntimeError("export_edges() needs finish() first")
        estimate = self.final_estimate
        if self.final_graph is None:  # fixed lag: no joint marginals of marginalised keyframes
            log.info("fixed-lag VIO: imu edges with the preintegration noise only, no vio edges")
            return imu_edges(self._imu_steps, estimate, {})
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


def latency_summary_ms(latency_s) -> dict | None:
    """Median, p95 and max of per-frame latencies given in seconds, in ms (None: none)."""
    latency = 1e3 * np.asarray(latency_s, dtype=np.float64)
    if not latency.size:
        return None
    return {"median": round(float(np.median(latency)), 2), "p95": round(float(np.percentile(latency, 95)), 2),
            "max": round(float(latency.max()), 2)}


def backend_summary(estimator: VioEstimator, latency_s: np.ndarray | None = None) -> dict:
    """metrics.json's ``vio``: the backend, its window and each keyframe's latency in ms
    (``latency_s``, else the estimator's own: tracks in -> pose out)."""
    options = estimator.options
    summary: dict = {"backend": options.backend, "keyframes": len(estimator.stamps)}
    if options.use_imu:  # the keyframes the camera carried from the one before, the IMU having a gap there
        summary["imu_gap_keyframes"] = list(estimator.imu_gap_keyframes)
    latency = latency_summary_ms(estimator.latency_seconds if latency_s is None else latency_s)
    if latency is not None:
        summary["latency_ms"] = latency
    if estimator.smoother.marginalises:
        sigmas = [float(np.sqrt(np.trace(c[3:, 3:]) / 3)) for c in estimator.oldest_pose_covariances.values()]
        summary.update({
            "lag_s": options.lag_s, "marginalise_step_s": options.marginalise_step_s,
            "window_tracks": options.window_tracks, "sliding_from_keyframe": estimator.sliding_from,
            "window_keyframes_max": estimator.window_keyframes_max,
            "landmarks": estimator.landmarks_made, "dropped_observations": estimator.dropped_observations,
            "oldest_state_position_sigma_m_median": round(float(np.median(sigmas)), 4) if sigmas else None})
    return summary
