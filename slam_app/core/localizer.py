"""Localisation in a prior map (``slam-app localize``): scans in, poses in the map's frame out,
each with a status (``localised``, ``lost``, ``outside map``). The prior map is never changed,
unless ``extend`` maps what lies outside it.

Per scan: a motion guess (constant velocity, scaled by the stamp gap), KISS-ICP's
point-to-point alignment against the prior map's voxels (its adaptive threshold: how far off the
guesses have been), one more alignment at a fixed, tight correspondence distance, and the share
of the scan the map explains (its fitness). After a poor motion guess (a hand-held sensor) the
scan is registered from more starts, and the pose whose points lie closest to the map's points
wins (the fitness cannot tell a sparse scan's nearby basins apart). Before the first pose, and after
``localize.relocalize_after_lost`` lost scans, the map is searched: the initial guess first
(when there is one), then Scan Context against every map keyframe, the nearest verified by the
same registration; a found pose is trusted when it explains enough of the scan and no distinct
hypothesis comes close. Until then the scan has no pose. Where a scan is past either end of
the path the map run drove (or far from it) it is ``outside map`` and followed by odometry
against its own recent scans (KISS-ICP's local map), or, with ``extend``, by the map run's
odometry backend (run over every scan) from where the first such scan registered against the
map's edge, and it grows the map.

Pure: records in, steps out; the run directory is the pipeline's (``pipelines/localize.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import gtsam
import numpy as np
from kiss_icp.mapping import VoxelHashMap
from kiss_icp.registration import Registration
from kiss_icp.threshold import get_threshold_estimator
from kiss_icp.voxelization import voxel_down_sample
from scipy.spatial import cKDTree

from slam_app.config import KeyframeConfig, LidarConfig, LocalizeConfig
from slam_app.errors import InputError, ScanError
from slam_app.lidar.information import nearest_distances
from slam_app.lidar.interface import Odometry
from slam_app.lidar.keyframes import KeyframeSelector
from slam_app.lidar.kiss import KissOdometry, kiss_config
from slam_app.lidar.odometry import make_odometry
from slam_app.lidar.preprocess import check_points_in_range
from slam_app.lidar.sweep_times import with_sweep_times
from slam_app.loop.descriptors import ScanContextParams, scan_context, shift_to_yaw
from slam_app.loop.search import nearest_places, yaw_transform
from slam_app.pointcloud import as_stored, voxel_downsample
from slam_app.types import Keyframe, LidarScan

LOCAL_SEARCH_ROUNDS = 3


class Status(str, Enum):
    localised = "localised"
    lost = "lost"
    outside = "outside map"


@dataclass(frozen=True, eq=False)
class PriorMap:
    """What a saved run gives localisation: its keyframes' optimised poses (K, 4, 4) and scans
    (lidar frame), one Scan Context descriptor per keyframe scan (K, rings, sectors) and where
    it drove: the positions, in order, of every scan it registered, one array per drive (a
    merged run has two)."""

    T_world_lidar: np.ndarray
    scans: Sequence[np.ndarray]
    descriptors: np.ndarray
    paths: Sequence[np.ndarray]


@dataclass(frozen=True, eq=False)
class LocalizationStep:
    """One scan: its status, its pose in the map frame (None while the map has not been found),
    the fitness of its registration against the prior map (None when it was not registered
    against it), what happened (a relocalisation, a search that found nothing) and, with
    ``extend``, the keyframe it added to the map."""

    scan_index: int
    stamp: float
    status: Status
    T_map_lidar: np.ndarray | None
    fitness: float | None
    event: str | None = None
    keyframe: Keyframe | None = None


@dataclass(frozen=True)
class _Hypothesis:
    T_map_lidar: np.ndarray
    fitness: float
    source: str


@dataclass(frozen=True)
class _Fit:
    """A registration's pose, the mean distance of the scan's points to the map's (cut at the
    inlier distance) and the share within it."""

    T_map_lidar: np.ndarray
    mean_distance: float
    fitness: float


def _translated(T: np.ndarray, offset: np.ndarray) -> np.ndarray:
    moved = T.copy()
    moved[:3, 3] += offset
    return moved


def _compressed_path(path: np.ndarray, min_step_m: float = 0.05) -> np.ndarray:
    """The path without steps shorter than ``min_step_m`` (a vehicle standing still): the
    first point, then each point at least that far from the last one kept."""
    if len(path) < 2:
        return path
    kept = [path[0]]
    for point in path[1:]:
        if np.linalg.norm(point - kept[-1]) >= min_step_m:
            kept.append(point)
    return np.asarray(kept)


def distance_past_path(path: np.ndarray, position: np.ndarray) -> tuple[float, float]:
    """Distance (m) of ``position`` from the polyline ``path`` (P, 3), and how far it lies past
    the nearer end of the path along the path's direction there (0 when the nearest point is
    not an end)."""
    a, b = path[:-1], path[1:]
    moving = np.einsum("ij,ij->i", b - a, b - a) > 0  # steps of no length have no direction: left out
    a, b = a[moving], b[moving]
    if len(a) == 0:  # one point: every way out of it is past it
        distance = float(np.linalg.norm(position - path[0]))
        return distance, distance
    ab = b - a
    length2 = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", position - a, ab) / length2, 0.0, 1.0)
    distances = np.linalg.norm(a + t[:, None] * ab - position, axis=1)
    i = int(np.argmin(distances))
    past = 0.0
    if i == 0 and t[0] == 0.0:
        past = float(-(position - a[0]) @ ab[0] / np.sqrt(length2[0]))
    elif i == len(ab) - 1 and t[-1] == 1.0:
        past = float((position - b[-1]) @ ab[-1] / np.sqrt(length2[-1]))
    return float(distances[i]), max(past, 0.0)


class MapPoints:
    """Map points for scoring a registration (a k-d tree), and the points an extended map
    gained since (a second, small tree, rebuilt as it grows)."""

    def __init__(self, points: np.ndarray) -> None:
        self.tree = cKDTree(points)
        self.added: list[np.ndarray] = []
        self.added_tree: cKDTree | None = None

    def extend(self, points: np.ndarray) -> None:
        self.added.append(points)
        self.added_tree = cKDTree(np.vstack(self.added))

    def distances(self, points: np.ndarray, T_map_points: np.ndarray, inlier_distance: float) -> np.ndarray:
        """Each of ``points`` (a regular subsample of at most 4000) moved by ``T_map_points``:
        its distance to the nearest map point, inf beyond ``inlier_distance``."""
        _, distances = nearest_distances(points, self.tree, T_map_points, inlier_distance)
        if self.added_tree is not None:
            distances = np.minimum(distances, nearest_distances(points, self.added_tree, T_map_points,
                                                                inlier_distance)[1])
        return distances

    def inlier_share(self, points: np.ndarray, T_map_points: np.ndarray, inlier_distance: float) -> float:
        """The share of ``points`` with a map point within ``inlier_distance`` (the fitness)."""
        distances = self.distances(points, T_map_points, inlier_distance)
        return float(np.isfinite(distances).mean()) if len(distances) else 0.0

    def mean_distance(self, points: np.ndarray, T_map_points: np.ndarray, inlier_distance: float) -> float:
        """The mean distance of ``points`` to the nearest map point, each cut at
        ``inlier_distance`` (m: lower is a closer fit)."""
        distances = self.distances(points, T_map_points, inlier_distance)
        return float(np.minimum(distances, inlier_distance).mean()) if len(distances) else inlier_distance


def _scaled_motion(delta: np.ndarray, scale: float) -> np.ndarray:
    return gtsam.Pose3.Expmap(scale * gtsam.Pose3.Logmap(gtsam.Pose3(delta))).matrix()


class Localizer:
    """Scans of a new recording tracked in ``prior``.

    ``initial_pose``: the first scan's guessed ``T_map_lidar``, taken when it registers (else
    the map is searched); without one (and without ``search``) the map's origin competes with
    the place hypotheses. ``search``: search the map
    from the first scan (no guess). ``extend``: scans outside the map are mapped into it, and
    keyframes are taken of them (``keyframes`` config).
    """

    def __init__(self, prior: PriorMap, config: LocalizeConfig, lidar: LidarConfig, keyframes: KeyframeConfig,
                 scan_context_params: ScanContextParams, initial_pose: np.ndarray | None = None,
                 search: bool = False, extend: bool = False) -> None:
        if len(prior.T_world_lidar) == 0:
            raise ValueError("the prior map has no keyframes")
        self.config = config
        self.lidar = lidar
        self.sc_params = scan_context_params
        self.extend = extend
        self.voxel = lidar.effective_voxel_size()
        self.inlier_distance = config.inlier_distance_m or self.voxel / 2
        kiss = lidar.kiss
        self.registration = Registration(kiss.registration.max_num_iterations, kiss.registration.convergence_criterion,
                                         kiss.registration.max_num_threads)
        points = kiss.mapping.max_points_per_voxel
        self.prior_voxels = VoxelHashMap(self.voxel, 1e9, points)
        world = np.vstack([scan @ T[:3, :3].T + T[:3, 3] for T, scan in zip(prior.T_world_lidar, prior.scans)])
        self.prior_voxels.add_points(world)  # the stored points themselves (up to the voxel's cap)
        self.fitness_points = MapPoints(voxel_downsample(world, self.voxel / 2))
        self.fine_voxel = self.voxel * config.score_voxel_fraction
        self.distance_points = MapPoints(voxel_downsample(world, self.fine_voxel))
        self.T_keyframes = np.asarray(prior.T_world_lidar)
        self.descriptors = np.asarray(prior.descriptors)
        self.ring_keys = self.descriptors.mean(axis=2)
        self.paths = [_compressed_path(np.asarray(path, dtype=np.float64)) for path in prior.paths]
        self.extending = False  # whether the last scan grew the map (with ``extend``)
        self.local_map = VoxelHashMap(self.voxel, lidar.max_range, points)
        self.kiss = KissOdometry(lidar)  # for scans with per-point times
        self.T_odometry_last: np.ndarray | None = None
        self.odometry_motion = False  # whether this scan's guess came from that odometry
        self.threshold = get_threshold_estimator(kiss_config(lidar))
        self.guess = None if search else (np.eye(4) if initial_pose is None else np.asarray(initial_pose, float))
        self.guess_given = initial_pose is not None  # a user's guess that registers is taken as it is
        self.selector = KeyframeSelector(keyframes.distance_m, keyframes.angle_deg)
        self.extension: list[Keyframe] = []
        # with extend: the map run's odometry backend over every scan, its pose of the last scan
        # (None when the backend could not register it) and where its world lies in the map
        self.backend: Odometry | None = make_odometry(lidar) if extend else None
        self.T_backend_world_lidar: np.ndarray | None = None
        self.T_map_backend_world: np.ndarray | None = None
        self.prior_drives = len(self.paths)  # the prior map's own drives come first in ``paths``
        self.T_last: np.ndarray | None = None
        self.delta = np.eye(4)
        self.delta_dt: float | None = None
        self.last_stamp: float | None = None
        self.lost_in_a_row = 0
        self.motion_model_error_m = 0.0  # how far the last constant-velocity guess was off

    # one scan -------------------------------------------------------------------------------
    def process(self, scan: LidarScan) -> LocalizationStep:
        """Raises InputError when the stamp does not follow the last scan's, ScanError (state
        unchanged) when the scan cannot be used."""
        if self.last_stamp is not None and scan.stamp <= self.last_stamp:
            raise InputError(scan.source, f"scan stamp {float(scan.stamp)!r} is not after the previous scan's "
                                          f"{float(self.last_stamp)!r} (timestamps go backwards)")
        scan = with_sweep_times(scan, self.lidar.sweep_times)
        keep = check_points_in_range(scan, self.lidar.min_range, self.lidar.max_range)
        if self.lidar.deskew and scan.times is not None:
            frame, prediction = self._deskewed_by_odometry(scan)
        else:
            frame, prediction = scan.points[keep], self._predict(scan.stamp)
            self.odometry_motion = False
        if self.backend is not None:
            self._register_with_backend(scan)
        frame_ds = voxel_down_sample(frame, self.voxel * 0.5)
        source = voxel_down_sample(frame_ds, self.voxel * 1.5)
        event = None
        fitness = None
        if prediction is None:
            found, event = self._acquire(source, frame_ds)
            if found is None:
                self.last_stamp = scan.stamp
                return LocalizationStep(scan.index, scan.stamp, Status.lost, None, None, event)
            T, fitness, status = found.T_map_lidar, found.fitness, Status.localised
        elif self._outside(prediction[:3, 3]):
            T, status = self._outside_pose(source, prediction), Status.outside
        else:
            T, fitness = self._track(source, frame_ds, prediction)
            status = Status.localised
            if fitness < self.config.min_fitness:
                self.lost_in_a_row += 1
                found = None
                if self.lost_in_a_row > self.config.relocalize_after_lost:
                    found, event = self._acquire(source, frame_ds)
                if found is not None:
                    T, fitness = found.T_map_lidar, found.fitness
                    self._forget_motion()  # the jump is the relocalisation's, not the motion's
                    prediction = None
                else:
                    T, status = self._odometry(source, prediction), Status.lost
        if status == Status.localised:
            self.lost_in_a_row = 0
            if self._outside(T[:3, 3]):
                status = Status.outside
        # without extend every drive is the prior map's, and the status above already says where the scan is
        in_prior_map = (not self._outside(T[:3, 3], self.paths[: self.prior_drives]) if self.extend
                        else status != Status.outside)
        if status == Status.outside:
            self.lost_in_a_row = 0
            if self.T_map_backend_world is None and self.T_backend_world_lidar is not None:
                self.T_map_backend_world = T @ np.linalg.inv(self.T_backend_world_lidar)
        elif in_prior_map:  # back in the prior map: a later exit is placed from where it leaves
            self.T_map_backend_world = None
        if prediction is not None:
            deviation = np.linalg.inv(prediction) @ T
            self.threshold.update_model_deviation(deviation)
            self.motion_model_error_m = float(np.linalg.norm(deviation[:3, 3]))
        keyframe = None
        if self.extend and status == Status.outside:
            keyframe = self._grow(scan, T, frame, frame_ds)
        elif in_prior_map:  # a scan tracked in the part extend mapped goes on with that drive
            self.extending = False
        if not self.odometry_motion:  # with point times the odometry keeps its own local map
            self.local_map.update(frame_ds, T)
        self._advance(scan.stamp, T)
        return LocalizationStep(scan.index, scan.stamp, status, T, fitness, event, keyframe)

    # inside -----------------------------------------------------------------------------------
    def _forget_motion(self) -> None:
        """After a relocalisation: the last pose was wrong, so its velocity and the recording's
        recent scans (placed by it) are dropped."""
        self.T_last = None
        self.delta, self.delta_dt = np.eye(4), None
        self.motion_model_error_m = 0.0
        self.local_map.clear()

    def _predict(self, stamp: float) -> np.ndarray | None:
        """Constant velocity over the stamp gap (a gap of two periods: twice the motion)."""
        if self.T_last is None:
            return None
        if self.delta_dt is None:
            return self.T_last.copy()
        return self.T_last @ _scaled_motion(self.delta, (stamp - self.last_stamp) / self.delta_dt)

    def _advance(self, stamp: float, T: np.ndarray) -> None:
        if self.T_last is not None and self.last_stamp is not None:
            self.delta = np.linalg.inv(self.T_last) @ T
            self.delta_dt = stamp - self.last_stamp
        self.T_last, self.last_stamp = T, stamp

    def _deskewed_by_odometry(self, scan: LidarScan) -> tuple[np.ndarray, np.ndarray | None]:
        """A scan with per-point times: KISS-ICP odometry over the recording's own scans
        deskews it (at the scan stamp) and gives the motion since the last scan, which moves
        the last map pose to this scan's guess. (Deskewing with the velocity of the map poses
        instead feeds their jitter back into the next deskew and diverges: measured on the
        simulator.)"""
        step = self.kiss.register(scan)
        guess = None
        if self.T_last is not None and self.T_odometry_last is not None:
            guess = self.T_last @ np.linalg.inv(self.T_odometry_last) @ step.T_world_lidar
        self.T_odometry_last = step.T_world_lidar
        self.odometry_motion = guess is not None
        return step.points, guess

    def _align(self, source: np.ndarray, voxels: VoxelHashMap, guess: np.ndarray,
               schedule: Sequence[float]) -> np.ndarray:
        T = guess
        for distance in schedule:
            T = np.asarray(self.registration.align_points_to_map(source, voxels, T, distance, distance / 3.0))
        return T

    def _odometry(self, source: np.ndarray, prediction: np.ndarray, voxels: VoxelHashMap | None = None) -> np.ndarray:
        """KISS-ICP's step from the motion guess, with its adaptive threshold: against the scans'
        own recent points (or ``voxels``: the prior map). The guess is already that when the
        odometry deskewed the scan."""
        if voxels is None and self.odometry_motion:
            return prediction
        voxels = self.local_map if voxels is None else voxels
        if voxels.empty():
            return prediction
        sigma = self.threshold.get_threshold()
        return np.asarray(self.registration.align_points_to_map(source, voxels, prediction, 3.0 * sigma, sigma))

    def _register_with_backend(self, scan: LidarScan) -> None:
        """``extend``: the map run's odometry backend registers the scan (last, so that a scan
        refused before leaves it untouched). A scan it cannot register is tracked without it,
        and the next scan outside the map is placed from the map again."""
        try:
            self.T_backend_world_lidar = self.backend.register(scan).T_world_lidar
        except ScanError:
            self.T_backend_world_lidar = None
            self.T_map_backend_world = None

    def _outside_pose(self, source: np.ndarray, prediction: np.ndarray) -> np.ndarray:
        """Outside the map: KISS-ICP odometry from the motion guess against the recording's own
        recent scans, or with ``extend`` against the map it grows. With ``extend``, from the
        second scan out on, the map run's odometry backend carries the first one's pose
        instead: registration against the map's edge as it grows drifts like odometry, and
        the configured backend drifts less."""
        if self.T_map_backend_world is not None and self.T_backend_world_lidar is not None:
            return self.T_map_backend_world @ self.T_backend_world_lidar
        return self._odometry(source, prediction, self.prior_voxels if self.extend else None)

    def _track(self, source: np.ndarray, frame_ds: np.ndarray, prediction: np.ndarray) -> tuple[np.ndarray, float]:
        """Against the prior map from the motion guess, or, when the last constant-velocity
        guess was more than ``localize.odometry_guess_above_m`` off (a hand-held sensor), from
        odometry against the recording's own recent scans first. When the map explains less
        of the scan than ``localize.retry_below_fitness``, or the motion guess was that far
        off, again coarse to fine from that guess and from the last pose (no motion: a stop, a
        jerk). Each result is aligned once more at ``localize.refine_correspondence_m`` and
        the one whose points lie closest to the map's is kept; after a guess that far off,
        that one is tried again from ``localize.local_search_step_m`` to either side along
        each axis (a sparse scan's registration stops in the first basin it reaches)."""
        guess = prediction
        uncertain_motion = self.motion_model_error_m > self.config.odometry_guess_above_m and not self.odometry_motion
        if uncertain_motion:
            guess = self._odometry(source, prediction)  # the recording's own recent scans first
        results = [self._odometry(source, guess, self.prior_voxels)]
        if uncertain_motion or self._fitness(frame_ds, results[0]) < self.config.retry_below_fitness:
            results += [self._align(source, self.prior_voxels, start, self.config.search_correspondence_schedule_m)
                        for start in (guess, self.T_last)]
        best = min((self._refined(source, frame_ds, T) for T in results), key=lambda fit: fit.mean_distance)
        if uncertain_motion and self.config.local_search_step_m > 0:
            best = self._local_search(source, frame_ds, best)
        return best.T_map_lidar, best.fitness

    def _local_search(self, source: np.ndarray, frame_ds: np.ndarray, best: _Fit) -> _Fit:
        """Coordinate descent over starts: from ``local_search_step_m`` to either side of the
        best pose along each map axis in turn, each start registered and taken when its points
        lie closer to the map's; rounds until none is, at most ``LOCAL_SEARCH_ROUNDS``."""
        step = self.config.local_search_step_m
        for _ in range(LOCAL_SEARCH_ROUNDS):
            improved = False
            for offset in (sign * step * axis for axis in np.eye(3) for sign in (-1.0, 1.0)):
                fit = self._refined(source, frame_ds, _translated(best.T_map_lidar, offset))
                if fit.mean_distance < best.mean_distance:
                    best, improved = fit, True
            if not improved:
                break
        return best

    def _refined(self, source: np.ndarray, frame_ds: np.ndarray, T: np.ndarray) -> _Fit:
        """One more alignment at ``localize.refine_correspondence_m``, and how well it fits."""
        T = self._align(source, self.prior_voxels, T, [self.config.refine_correspondence_m or self.voxel])
        return _Fit(T, self.distance_points.mean_distance(frame_ds, T, self.inlier_distance),
                    self._fitness(frame_ds, T))

    def _fitness(self, frame_ds: np.ndarray, T: np.ndarray) -> float:
        return self.fitness_points.inlier_share(frame_ds, T, self.inlier_distance)

    def _outside(self, position: np.ndarray, paths: Sequence[np.ndarray] | None = None) -> bool:
        """Past either end of every drive of the map (or of ``paths``), or too far from all."""
        for path in self.paths if paths is None else paths:
            distance, past = distance_past_path(path, position)
            if distance <= self.config.max_path_distance_m and past <= self.config.end_margin_m:
                return False
        return True

    def _acquire(self, source: np.ndarray, frame_ds: np.ndarray) -> tuple[_Hypothesis | None, str]:
        """The first pose, or one after being lost: the initial guess (on the first try only) and
        the map's keyframes nearest by Scan Context, each verified by registration; the best is
        trusted when it explains enough of the scan and no distinct hypothesis comes close."""
        config = self.config
        hypotheses = []
        if self.guess is not None:
            T = self._align(source, self.prior_voxels, self.guess, self.config.search_correspondence_schedule_m)
            guess = _Hypothesis(T, self._fitness(frame_ds, T), "the initial pose")
            self.guess = None
            if self.guess_given and guess.fitness >= config.relocalize_min_fitness:  # the user's word, confirmed
                return guess, f"localised at the initial pose (fitness {guess.fitness:.2f})"
            hypotheses.append(guess)
        hypotheses += self._hypotheses(source, frame_ds)
        if not hypotheses:
            return None, "no map keyframe looks like this scan: trying the next scan"
        best = max(hypotheses, key=lambda h: h.fitness)
        rivals = [h.fitness for h in hypotheses
                  if np.linalg.norm(h.T_map_lidar[:3, 3] - best.T_map_lidar[:3, 3]) > config.relocalize_distinct_m]
        rival = max(rivals, default=0.0)
        if best.fitness < config.relocalize_min_fitness:
            return None, (f"the best place, {best.source}, explains {best.fitness:.2f} of the scan (below "
                          f"{config.relocalize_min_fitness}): trying the next scan")
        if rival > best.fitness - config.relocalize_ambiguity_margin:
            return None, (f"ambiguous: {best.source} explains {best.fitness:.2f} of the scan, a place "
                          f"{config.relocalize_distinct_m} m or more away {rival:.2f}: trying the next scan")
        refined = self._refined(source, frame_ds, best.T_map_lidar)
        return (_Hypothesis(refined.T_map_lidar, refined.fitness, best.source),
                f"localised at {best.source} (fitness {best.fitness:.2f}; next distinct place {rival:.2f})")

    def _hypotheses(self, source: np.ndarray, frame_ds: np.ndarray) -> list[_Hypothesis]:
        config = self.config
        places = nearest_places(scan_context(frame_ds, self.sc_params), self.descriptors, self.ring_keys,
                                4 * config.relocalize_candidates)
        places = [place for place in places if place[1] <= config.relocalize_max_descriptor_distance]
        schedule = self.config.search_correspondence_schedule_m
        hypotheses = []
        for k, distance, shift in places[: config.relocalize_candidates]:
            yaw = shift_to_yaw(shift, self.sc_params.sectors)
            guess = self.T_keyframes[k] @ yaw_transform(-yaw)
            T = self._align(source, self.prior_voxels, guess, schedule)
            hypotheses.append(_Hypothesis(T, self._fitness(frame_ds, T), f"map keyframe {k} (descriptor "
                                                                         f"{distance:.2f})"))
        return hypotheses

    def _grow(self, scan: LidarScan, T: np.ndarray, frame: np.ndarray, frame_ds: np.ndarray) -> Keyframe | None:
        """``extend``: the scan's points into the prior map; a keyframe when it is one."""
        self.prior_voxels.add_points(frame_ds @ T[:3, :3].T + T[:3, 3])
        self.distance_points.extend(voxel_downsample(frame, self.fine_voxel) @ T[:3, :3].T + T[:3, 3])
        if not self.selector.is_keyframe(T):
            return None
        points = as_stored(frame_ds)
        keyframe = Keyframe(len(self.extension), scan.index, scan.stamp, T, points)
        self.extension.append(keyframe)
        self.fitness_points.extend(points @ T[:3, :3].T + T[:3, 3])
        if self.extending:  # the stretch outside the map so far is one more drive of it
            self.paths[-1] = np.vstack([self.paths[-1], T[:3, 3]])
        else:
            self.paths.append(T[None, :3, 3].copy())
            self.extending = True
        self.T_keyframes = np.concatenate([self.T_keyframes, T[None]])
        self.descriptors = np.concatenate([self.descriptors, scan_context(points, self.sc_params)[None]])
        self.ring_keys = self.descriptors.mean(axis=2)
        return keyframe
