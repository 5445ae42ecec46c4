"""LOAM-style lidar odometry with the interface of the KISS-ICP backend (``register(scan)`` ->
``OdometryStep`` with the pose and a 6x6 information matrix)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace

import gtsam
import numpy as np

from slam_app.config import LidarConfig
from slam_app.errors import ScanError
from slam_app.lidar.first_motion import first_motion, first_scan_points
from slam_app.lidar.interface import OdometryStep
from slam_app.lidar.loam.features import Features, extract_features, resolve_sensor
from slam_app.lidar.loam.registration import FeatureMap, RegistrationResult, register
from slam_app.lidar.other_backend import KISS_SOURCE_VOXEL, kiss_point_to_point
from slam_app.lidar.preprocess import check_point_times, check_points_in_range
from slam_app.lidar.self_check import (
    ALL_STARTS,
    COARSE_FACTOR,
    COARSE_VOXEL,
    OTHER_BACKEND,
    Registered,
    build_self_check,
    other_starts,
    weakest_translation,
)
from slam_app.pointcloud import transformed, voxel_downsample
from slam_app.types import LidarScan

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class FirstScanAgain:
    """The first scan deskewed once the second gave the motion: the feature map made from it,
    its pose at its sweep's middle and its step (``OdometryStep.first_scan_again``)."""

    feature_map: FeatureMap
    T_world_middle: np.ndarray
    step: OdometryStep


@dataclass(frozen=True, eq=False)
class PreparedScan:
    """One scan ready for features: ``points`` (lidar frame at the sweep's middle when
    deskewed with a motion, else at the stamp), their rings, ``T_stamp_middle``, the lidar's
    motion from the stamp to that middle (identity without a motion), and whether the scan has
    point times to deskew with (``deskewed``; the first scan's wait for the motion, see
    ``LoamOdometry.start``). ``first_again``: on the second scan, the first one again."""

    points: np.ndarray
    rings: np.ndarray | None
    T_stamp_middle: np.ndarray
    deskewed: bool
    first_again: FirstScanAgain | None = None


def right_information(hessian_left: np.ndarray, T_world_lidar: np.ndarray, rmse: float, matches: int,
                      effective_points: float = 100.0, min_sigma: float = 0.05) -> np.ndarray:
    """The registration Hessian (left, world-frame perturbation) as an information matrix in the
    pose's right (body-frame) tangent space, as gtsam uses: ``Ad^T H Ad``; scaled like
    ``registration_information``: shape from the geometry, size from the residual RMSE, with
    ``effective_points`` independent measurements."""
    adjoint = gtsam.Pose3(T_world_lidar).AdjointMap()
    H = adjoint.T @ hessian_left @ adjoint
    sigma = max(rmse if np.isfinite(rmse) else 1.0, min_sigma)
    return H / max(matches, 1) * effective_points / sigma**2


class LoamOdometry:
    """Features per scan, scan-to-map registration from a constant-velocity prediction (checked,
    ``lidar/self_check.py``: a registration that looks wrong is done again from other starts),
    map update."""

    def __init__(self, config: LidarConfig) -> None:
        self.config = config
        self.loam = config.loam
        self.map = FeatureMap(self.loam)
        self.T_last = np.eye(4)  # the last scan's pose at its stamp
        self.T_last_middle = np.eye(4)  # ... at the middle of its sweep (the stamp's without point times)
        self.delta = np.eye(4)  # motion of the last scan step (lidar frame)
        self.last_stamp: float | None = None
        self.scans = 0
        self.sensor: str | None = None
        self.still_chosen = 0  # scans where the no-motion start won (still_hypothesis_margin)
        self.guess_given = False  # set_motion_guess called since the last scan
        self.first_points: np.ndarray | None = None  # the first scan's, until the second registers
        self.first_scan: LidarScan | None = None  # the first scan, with point times, until then
        self.last_points: np.ndarray | None = None  # the last scan's (at its stamp), for the self-check
        self.check = build_self_check(config.self_check, ALL_STARTS)  # run only when enabled
        self.pending_still = False  # whether the still start won on the scan being registered
        self.last_step_s: float | None = None  # the time the last motion (``delta``) took

    def motion_guess(self) -> np.ndarray:
        return self.delta.copy()

    def set_motion_guess(self, T_delta: np.ndarray) -> None:
        self.delta = np.array(T_delta, dtype=np.float64)
        self.guess_given = True

    def summary(self) -> dict:
        out = {"kind": "loam", "loam_still_start_chosen": self.still_chosen}
        if self.config.self_check.enabled:
            out["self_check"] = self.check.summary()
        return out

    def predicted_pose(self, points: np.ndarray) -> np.ndarray:
        """Where the next registration starts: the constant-velocity prediction, or on the second
        scan (no velocity yet, none given) the first motion searched (``lidar/first_motion.py``)."""
        if self.scans == 1 and not self.guess_given and self.first_points is not None:
            return self.T_last @ first_motion(self.first_points, points, self.config.effective_voxel_size())
        return self.T_last @ self.delta

    def prepare(self, scan: LidarScan, T_delta: np.ndarray | None = None, period: float | None = None
                ) -> PreparedScan:
        """Range-cropped points and their rings; with point times, deskewed to the middle of the
        sweep under the constant velocity ``T_delta`` over ``period`` (default: the last step's
        motion over its duration, or a given motion guess over this step). To the middle, as
        KISS-ICP does: a velocity error then stretches the scan about its middle instead of
        shifting it. (Deskewed to the stamp, with the velocity from the stamps' poses, each error
        fed back into the next scan's velocity, and the steps swung by +-30 %: 0.3 m of 0.47 m on
        the simulator.) The first scan has no motion yet: ``start`` deskews it with the second."""
        keep = check_points_in_range(scan, self.config.min_range, self.config.max_range)
        if keep.all():  # no copy (a KITTI scan lies within the 100 m)
            keep = slice(None)
        points = scan.points[keep]
        rings = None if scan.rings is None else scan.rings[keep]
        if not (self.config.deskew and scan.times is not None):
            return PreparedScan(points, rings, np.eye(4), False)
        check_point_times(scan)
        if self.last_stamp is None:
            return PreparedScan(points, rings, np.eye(4), True)
        if T_delta is None:
            T_delta = self.delta
        if period is None:
            given = self.guess_given or self.last_step_s is None
            period = scan.stamp - self.last_stamp if given else self.last_step_s
        times = scan.times[keep]
        twist = gtsam.Pose3.Logmap(gtsam.Pose3(T_delta)) / max(period, 1e-3)  # per second, body frame
        middle = 0.5 * (float(times.min()) + float(times.max())) if len(times) else 0.0
        T_stamp_middle = gtsam.Pose3.Expmap(middle * twist).matrix()
        return PreparedScan(_deskew(points, times - middle, twist), rings, T_stamp_middle, True)

    def features(self, points: np.ndarray, rings: np.ndarray | None) -> Features:
        if self.sensor is None:
            self.sensor = resolve_sensor(self.loam, points, rings)
            log.info("LOAM features: sensor model %s", self.sensor)
        return extract_features(points, self.loam, rings, self.sensor)

    def start(self, scan: LidarScan) -> tuple[PreparedScan, np.ndarray]:
        """The scan prepared and the pose (at its stamp) its registration starts from. On the
        second scan of a recording with point times, neither it nor the first could be deskewed
        before the first motion was known: both are prepared again with it, and the first
        scan's features go into a new map (``PreparedScan.first_again``, which ``finish``
        keeps). Changes no state: a ScanError after it leaves the odometry as it was."""
        prepared = self.prepare(scan)
        T_guess = self.predicted_pose(prepared.points)
        if self.first_scan is None or not prepared.deskewed:
            return prepared, T_guess
        T_delta = np.linalg.inv(self.T_last) @ T_guess
        period = scan.stamp - self.last_stamp
        first = self.prepare(self.first_scan, T_delta, period)
        T_first_middle = self.T_last @ first.T_stamp_middle
        feature_map = FeatureMap(self.loam)
        feature_map.add(self.features(first.points, first.rings), T_first_middle)
        step = OdometryStep(self.first_scan.stamp, self.T_last, transformed(first.points, first.T_stamp_middle),
                            None, True)
        prepared = self.prepare(scan, T_delta, period)
        return replace(prepared, first_again=FirstScanAgain(feature_map, T_first_middle, step)), T_guess

    def register(self, scan: LidarScan) -> OdometryStep:
        prepared, T_guess = self.start(scan)
        features = self.features(prepared.points, prepared.rings)
        if len(features.edges) + len(features.planes) < 10:
            raise ScanError(scan.source, f"only {len(features.edges)} edge and {len(features.planes)} planar features")
        step = self.finish(scan, prepared, features, self.refine(features, T_guess, prepared))
        if prepared.first_again is None:
            return step
        return OdometryStep(step.stamp, step.T_world_lidar, step.points, None, True, step.information,
                            prepared.first_again.step)

    def refine(self, features: Features, T_guess: np.ndarray, prepared: PreparedScan
               ) -> tuple[np.ndarray, np.ndarray | None]:
        """Registration from ``T_guess`` (the pose at the scan stamp; first scan: the guess
        itself) -> the pose at the stamp, information. Changes no state (``finish`` does).

        With ``still_hypothesis_margin``, a second registration starts from the last pose, and
        wins when it matches clearly more features. Then, with ``lidar.self_check``, a result that
        looks wrong is registered again from other starts (``checked``)."""
        feature_map = self.map if prepared.first_again is None else prepared.first_again.feature_map
        self.check.discard()
        self.pending_still = False
        if len(feature_map) == 0:
            return T_guess, None
        to_middle = prepared.T_stamp_middle
        result = register(features, feature_map, T_guess @ to_middle, self.loam)
        margin = self.loam.still_hypothesis_margin
        if margin is not None and self.scans > 1:
            still = register(features, feature_map, self.T_last @ to_middle, self.loam)
            if still.matches > margin * result.matches:
                result, self.pending_still = still, True
        if self.config.self_check.enabled and self.scans > 1:
            result = self.checked(result, features, feature_map, T_guess, prepared)
        T_stamp = result.T_world_lidar @ np.linalg.inv(to_middle)
        # a left (world-frame) perturbation moves the pose at the middle and at the stamp alike
        information = right_information(result.hessian, T_stamp, result.rmse, result.matches)
        return T_stamp, information

    def checked(self, result: RegistrationResult, features: Features, feature_map: FeatureMap,
                T_guess: np.ndarray, prepared: PreparedScan) -> RegistrationResult:
        """The self-check (``lidar/self_check.py``) on LOAM's own matches: ``result``, or when
        it looks wrong the best of it and the registrations from the other starts (most inliers).
        What it did is recorded when the scan is kept (``finish``)."""
        count = max(len(features.edges) + len(features.planes), 1)

        def registered(outcome: RegistrationResult) -> Registered:
            return Registered(outcome.T_world_lidar, outcome.inliers / count,
                              weakest_translation(outcome.hessian, outcome.matches), outcome)

        def register_from(T_start: np.ndarray) -> Registered:
            return registered(register(features, feature_map, T_start, self.loam))

        voxel = self.config.effective_voxel_size()
        own = self._own_starts(features, feature_map, prepared.points, T_guess @ prepared.T_stamp_middle)
        starts = other_starts(self.T_last, lambda: first_scan_points(self.last_points, voxel), prepared.points, voxel,
                              own, prepared.T_stamp_middle)
        kept = self.check.run(registered(result), T_guess @ prepared.T_stamp_middle,
                              np.linalg.inv(self.T_last) @ T_guess, register_from, starts)
        return kept.detail

    def _own_starts(self, features: Features, feature_map: FeatureMap, points: np.ndarray, T_start: np.ndarray
                   ) -> dict[str, Callable[[], np.ndarray]]:
        """The self-check's starts LOAM makes itself from ``T_start`` (the prediction, at the
        sweep's middle): KISS-ICP's point-to-point registration of ``points`` (at KISS-ICP's
        source voxel) on the feature map's points, its threshold one lidar voxel (LOAM keeps no
        adaptive one: correspondences within 3 voxels); and its own registration of the
        features at ``COARSE_FACTOR`` their voxels and robust scale (the map's neighbour
        distance stays: ``self_check.other_starts``)."""
        voxel = self.config.effective_voxel_size()
        loam = self.loam

        def other_backend() -> np.ndarray:
            map_points = np.vstack([feature_map.edges, feature_map.planes])
            return kiss_point_to_point(voxel_downsample(points, KISS_SOURCE_VOXEL * voxel), map_points, T_start,
                                       self.config.kiss, voxel, self.config.max_range, sigma=voxel)

        def coarse_voxel() -> np.ndarray:
            coarse = Features(voxel_downsample(features.edges, COARSE_FACTOR * loam.edge_voxel),
                              voxel_downsample(features.planes, COARSE_FACTOR * loam.plane_voxel))
            coarse_config = loam.model_copy(update={"robust_scale": COARSE_FACTOR * loam.robust_scale})
            return register(coarse, feature_map, T_start, coarse_config).T_world_lidar

        return {OTHER_BACKEND: other_backend, COARSE_VOXEL: coarse_voxel}

    def finish(self, scan: LidarScan, prepared: PreparedScan, features: Features,
               pose: tuple[np.ndarray, np.ndarray | None]) -> OdometryStep:
        """The scan registered at ``pose`` (at its stamp): its features into the map, the motion
        and the points moved to the stamp."""
        T, information = pose
        if prepared.first_again is not None:
            self.map = prepared.first_again.feature_map
            self.T_last_middle = prepared.first_again.T_world_middle
        self.check.commit()
        self.still_chosen += self.pending_still
        self.pending_still = False
        T_middle = T @ prepared.T_stamp_middle
        self.map.add(features, T_middle)
        points = prepared.points if not prepared.deskewed else transformed(prepared.points, prepared.T_stamp_middle)
        # the motion between the sweeps' middles: what the registration measures, not the stamp
        # poses, which depend on the velocity used to move back to the stamp (a feedback loop)
        self.delta = np.linalg.inv(self.T_last_middle) @ T_middle if self.scans else np.eye(4)
        self.last_step_s = None if self.last_stamp is None else scan.stamp - self.last_stamp
        self.T_last = T
        self.T_last_middle = T_middle
        self.last_points = points
        self.last_stamp = scan.stamp
        self.first_points = first_scan_points(points, self.config.effective_voxel_size()) if self.scans == 0 else None
        first_with_times = self.scans == 0 and self.config.deskew and scan.times is not None
        self.first_scan = scan if first_with_times else None
        self.guess_given = False
        self.scans += 1
        return OdometryStep(scan.stamp, T, points, None, prepared.deskewed, information)


def _deskew(points: np.ndarray, times: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Move each point from its firing time (``times``: s after the reference time, negative
    before it) to the reference time under a constant body-frame ``twist`` (rotation first, per
    second): first-order, as the motion in one sweep is small."""
    omega, velocity = twist[:3], twist[3:]
    tau = times[:, None]
    return points + tau * (np.cross(omega, points) + velocity)
