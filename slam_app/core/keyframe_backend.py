"""Keyframe back-end: the pose graph fed with lidar odometry edges, IMU factors and verified
loops (Scan Context candidates, ICP verification)."""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import gtsam
import numpy as np

from slam_app.choices import Factorization, Initialization, RobustKernel
from slam_app.config import GraphSolverConfig, LoopConfig
from slam_app.core.keyframe_scans import KeyframeScans
from slam_app.graph.gps_factors import T_GPS_WORLD, GpsFixFactor, GpsLink, gps_factors
from slam_app.graph.imu_factors import ImuChain, LidarImu
from slam_app.graph.pose_graph import Edge, PoseGraph
from slam_app.lidar.information import registration_information, with_direction_scaled, with_translation_along
from slam_app.lidar.last_scan import LastScan
from slam_app.loop.descriptors import scan_context_params
from slam_app.loop.search import Candidate, PlaceDatabase
from slam_app.loop.submap import submap_points
from slam_app.loop.verify import VerifyParams, verify_loop
from slam_app.trajectory import Trajectory
from slam_app.types import Keyframe
from slam_app.vio.camera_edges import CameraMotion

log = logging.getLogger(__name__)

#: Well-held keyframe steps whose median is the "recent" one of a weak lidar step: long enough
#: that a gradual entry into a tunnel (the simulator's: its hold falls tenfold over some 20
#: keyframes) does not carry the reference down with it.
WEAK_LIDAR_HISTORY = 100
#: Once no step has held for this long (s of recording), the surroundings have changed for good
#: (a bare highway after a town, not a tunnel): the last ``WEAK_LIDAR_HISTORY`` steps, weak or
#: not, become the reference. Longer than the simulator's 170 m tunnel (21 s at 8 m/s); a tunnel
#: driven for longer stops being called degenerate after it.
WEAK_LIDAR_REFERENCE_AGE_S = 60.0
#: Share of its information an odometry edge keeps along the direction a degenerate step's
#: registration holds weakly: almost none, so that the IMU and camera carry that direction; the
#: rest keeps a lidar-only graph solvable there (the odometry's value stands where nothing else
#: says otherwise).
DEGENERATE_INFORMATION_SHARE = 1e-4
#: Once a step is degenerate the next ones are too until their hold is back above this many
#: times ``weak_lidar_ratio`` of the recent median (hysteresis: inside the simulator's tunnel
#: the hold wanders between 0.03 and 0.19 of the town's, bench/lidar_hold.py).
DEGENERATE_EXIT_FACTOR = 2.5
#: Keyframes between full reads of the graph's estimate for the radius search (the newest
#: keyframes' positions are read one by one in between; a full read costs the whole graph).
POSITIONS_FULL_READ_KEYFRAMES = 25


@dataclass
class LoopStats:
    candidates: int = 0
    verified: int = 0
    accepted: int = 0
    rejected: int = 0
    by_source: dict = field(default_factory=lambda: {"descriptor": 0, "radius": 0})

    def as_dict(self) -> dict:
        return {"candidates": self.candidates, "verified": self.verified, "accepted": self.accepted,
                "rejected": self.rejected, "candidates_by_source": dict(self.by_source)}


class KeyframeBackend:
    """Owns the pose graph and the place database; called once per keyframe."""

    # class defaults: a checkpoint written before the camera came loads without them
    gps_fixes: list[GpsFixFactor] = []  # (never appended to: replaced in the final batch)
    camera: CameraMotion | None = None
    camera_every_keyframe = False
    weak_lidar_ratio = 0.2

    def __init__(self, config: LoopConfig, solver: GraphSolverConfig, scans: KeyframeScans,
                 odometry_correspondence_m: float,
                 imu: LidarImu | None = None, initialization: Initialization = Initialization.auto,
                 gnc_inlier_probability: float = 0.99, imu_gravity_window_s: float = 10.0,
                 imu_measure_gyro: bool = True, gps: GpsLink | None = None,
                 camera: CameraMotion | None = None, camera_every_keyframe: bool = False,
                 weak_lidar_ratio: float = 0.2) -> None:
        """``solver``: how odometry edges are weighed and the graph solved (``graph.lidar_only``
        or ``graph.with_imu``); ``scans``: the keyframes' points (the caller adds each keyframe's
        before ``add_keyframe``); ``imu``: add IMU factors between keyframes (the chain starts once
        the keyframes it covers span ``imu_gravity_window_s``, with the gyro measured against
        them when ``imu_measure_gyro``: ``ImuChain``); ``initialization``: where the
        final batch starts (``PoseGraph.global_guess``); ``gps``: the final batch is solved
        again with GPS factors (``graph/gps_factors.py``) and ``T_gps_world``. A keyframe step the
        lidar holds weakly (``_weak_lidar``: a frame gap in it, or a point-to-plane registration
        whose worst-held translation is below ``weak_lidar_ratio`` of the recent median) is
        recorded in ``weak_lidar``; a degenerate one's odometry edge keeps
        ``DEGENERATE_INFORMATION_SHARE`` of its information along that direction. ``camera``:
        such a step, or every one with ``camera_every_keyframe``, gets a ``camera`` edge to the
        keyframe before where the camera saw that step (``CameraMotion.edge``;
        ``camera_steps_missed`` lists the steps it did not)."""
        self.config = config
        self.initialization_choice = initialization
        self.initialization: dict = {}
        self.solver = solver
        self.odometry_robust = None if solver.odometry_kernel == RobustKernel.none else solver.odometry_kernel.value
        self.odometry_robust_param = solver.odometry_kernel_param
        # None: odometry and loop edges share one information scale
        self.odometry_effective_points = (solver.odometry_effective_points if solver.odometry_effective_points
                                          is not None else config.effective_points)
        self.graph = PoseGraph(qr=solver.factorization == Factorization.qr,
                               isam_qr=solver.isam_factorization == Factorization.qr,
                               relinearize_threshold=solver.relinearize_threshold,
                               gnc_inlier_probability=gnc_inlier_probability)
        self.imu_chain = (ImuChain(imu, self.graph, init_window_s=imu_gravity_window_s, measure_gyro=imu_measure_gyro)
                          if imu is not None else None)
        self.odometry_correspondence_m = odometry_correspondence_m
        self.gps = gps
        self.gps_fixes: list[GpsFixFactor] = []  # the final batch's GPS factors, what each says
        self.camera = camera
        self.camera_every_keyframe = camera_every_keyframe
        self.weak_lidar_ratio = weak_lidar_ratio
        self.camera_steps_missed: list[int] = []  # keyframes that wanted a camera edge and got none
        self.weak_lidar: dict[int, dict] = {}  # keyframe -> why the lidar holds its step weakly
        self.hold_shares: list[float] = []  # every measured step's hold over the recent median
        # the last steps' worst-held translation (LastScan.hold), the "recent median"'s: those that
        # held, and all of them (the reference once none has held for WEAK_LIDAR_REFERENCE_AGE_S)
        self._translation_strength: deque[float] = deque(maxlen=WEAK_LIDAR_HISTORY)
        self._every_strength: deque[float] = deque(maxlen=WEAK_LIDAR_HISTORY)
        self._last_held_stamp: float | None = None
        self.gps_summary: dict | None = None
        self.T_gps_world: np.ndarray | None = None
        self.scans = scans
        self.keyframes: list[Keyframe] = []  # T_world_lidar = odometry pose; points in ``scans``
        self.places = PlaceDatabase(
            scan_context_params(config),
            config.min_path_gap_m, config.ring_key_candidates, config.max_descriptor_distance, config.radius_m)
        self.verify_params = VerifyParams(tuple(config.icp_correspondence_schedule_m), config.min_fitness,
                                          config.max_rmse_m, effective_points=config.effective_points,
                                          voxel_size=config.icp_voxel_m)
        self._last_loop_keyframe = -10**9
        self._positions = np.empty((0, 3))  # keyframe positions for the radius search
        self._positions_read_at = -10**9  # the keyframe of the last full read
        self.stats = LoopStats()
        self.path_length = 0.0

    def __setstate__(self, state: dict) -> None:
        """A checkpoint from before the camera: its lists start empty."""
        self.__dict__.update({"camera_steps_missed": [], "weak_lidar": {}, "hold_shares": [], **state})
        # a checkpoint's reference may be from when it held fewer steps, or had no age limit
        self._translation_strength = deque(state.get("_translation_strength", ()), maxlen=WEAK_LIDAR_HISTORY)
        self._every_strength = deque(state.get("_every_strength", self._translation_strength),
                                     maxlen=WEAK_LIDAR_HISTORY)
        self._last_held_stamp = state.get("_last_held_stamp")

    def _submap(self, center: int, before: int, after: int) -> np.ndarray:
        """Keyframe scans around ``center`` in its lidar frame (odometry poses: locally consistent)."""
        low, high = max(0, center - before), min(len(self.keyframes), center + after + 1)
        near = self.keyframes[low:high]
        return submap_points([k.T_world_lidar for k in near], [self.scans.points(k.id) for k in near], center - low,
                             before, after)

    def replace_first_keyframe(self) -> None:
        """Keyframe 0, while it is the only one, got new points in ``scans`` (its pose unchanged)."""
        if len(self.keyframes) != 1:
            raise ValueError("only keyframe 0, while it is the only one, can be replaced")
        if self.config.enabled:
            self.places.replace(0, self._submap(0, self.config.submap_keyframes - 1, 0))

    def add_keyframe(self, keyframe: Keyframe, lidar_gap: bool = False) -> list[Edge]:
        """Add a keyframe (its odometry edge, camera edge, IMU factor, loop search); returns the
        loop edges accepted with it. ``lidar_gap``: scans are missing since the last keyframe."""
        k = keyframe.id
        accepted: list[Edge] = []
        self.keyframes.append(keyframe)
        if k == 0:
            self.graph.add_node(0, keyframe.stamp, keyframe.T_world_lidar)
        else:
            previous = self.keyframes[k - 1]
            T_prev_k = np.linalg.inv(previous.T_world_lidar) @ keyframe.T_world_lidar
            last = LastScan(self.scans.points(k - 1), np.eye(4))  # its k-d tree serves both below
            weak, unheld_direction = self._weak_lidar(k, lidar_gap, last, T_prev_k)
            camera_step = (self._camera_step(previous, keyframe)
                           if self.camera is not None and (self.camera_every_keyframe or weak) else None)
            quality = registration_information(self.scans.points(k), last.tree, T_prev_k,
                                               self.odometry_correspondence_m, self.odometry_effective_points)
            information, T_measured = quality.information, T_prev_k
            if unheld_direction is not None:
                # the lidar's motion along that direction is not a measurement: it keeps almost no
                # information there, and takes its value there from the camera or the IMU (the
                # odometry's own wrong motion left there would still turn the solution through the
                # pose's log map); the edge's tangent is keyframe k's frame, the direction k-1's
                other, source = ((camera_step[0], "camera") if camera_step is not None
                                 else self._motion_by_others(previous, keyframe.stamp))
                if other is not None:
                    T_measured = with_translation_along(T_prev_k, other, unheld_direction)
                    self.weak_lidar[k]["along_from"] = source
                information = with_direction_scaled(information, T_measured[:3, :3].T @ unheld_direction,
                                                    DEGENERATE_INFORMATION_SHARE)
            self.path_length += float(np.linalg.norm(T_measured[:3, 3]))
            self.graph.add_node(k, keyframe.stamp, self.graph.predict(T_measured, k - 1))
            self.graph.add_edge(Edge(k - 1, k, "odometry", T_measured, information,
                                     robust=self.odometry_robust, robust_param=self.odometry_robust_param,
                                     info={"fitness": quality.fitness, "inlier_rmse": quality.inlier_rmse}))
            if camera_step is not None:
                self.graph.add_edge(Edge(k - 1, k, "camera", *camera_step))
        if self.imu_chain is not None:
            self.imu_chain.add(self.keyframes)
        if self.config.enabled:
            self.places.add(self._submap(k, self.config.submap_keyframes - 1, 0), self.path_length)
            # no loop search from or to a degenerate keyframe: where the lidar cannot hold its own
            # motion along a direction, ICP cannot tell the place from its neighbours along it
            if k - self._last_loop_keyframe > self.config.cooldown_keyframes and not self._degenerate(k):
                for candidate in self._candidates(k):
                    edge = self._try_loop(candidate)
                    if edge.accepted:
                        self._last_loop_keyframe = k
                        accepted.append(edge)
                        break
        self.graph.update()
        return [edge for edge in accepted if edge.accepted]  # a solver failure may have dropped it

    @property
    def lidar_degenerate(self) -> bool:
        """Whether the newest keyframe's step was a degenerate registration (``weak_lidar``)."""
        return self._degenerate(len(self.keyframes) - 1)

    @property
    def carries_degenerate_steps(self) -> bool:
        """Whether a sensor beside the lidar (camera, IMU) can measure a degenerate step."""
        return self.camera is not None or self.imu_chain is not None

    def _degenerate(self, k: int) -> bool:
        return self.weak_lidar.get(k, {}).get("reason") == "degenerate"

    def _weak_lidar(self, k: int, lidar_gap: bool, last: LastScan, T_prev_k: np.ndarray
                    ) -> tuple[bool, np.ndarray | None]:
        """Whether keyframe k's step is held weakly by the lidar (recorded in ``weak_lidar``),
        and, for a degenerate registration, the direction it does not hold (a unit vector in
        keyframe k-1's frame). The worst-held direction of translation (the point-to-plane Hessian
        against the last keyframe's scan ``last``, ``LastScan.hold``) is measured against the
        median of the last ``WEAK_LIDAR_HISTORY`` steps that were neither (a tunnel's steps do
        not become its reference; after ``WEAK_LIDAR_REFERENCE_AGE_S`` without one, the last steps
        whatever they were). Degenerate: below ``weak_lidar_ratio`` of it, or below
        ``DEGENERATE_EXIT_FACTOR`` times that after a degenerate step. Weak: a frame gap in the
        step, or a hold below ``DEGENERATE_EXIT_FACTOR * weak_lidar_ratio`` (a tunnel's entrance
        and exit: the registration goes wrong before its geometry is gone)."""
        if lidar_gap:
            self.weak_lidar[k] = {"reason": "frame gap"}
            return True, None
        strength, direction = last.hold(self.scans.points(k), T_prev_k, self.odometry_correspondence_m)
        stamp = self.keyframes[k].stamp
        if self._last_held_stamp is not None and stamp - self._last_held_stamp > WEAK_LIDAR_REFERENCE_AGE_S:
            self._translation_strength = deque(self._every_strength, maxlen=WEAK_LIDAR_HISTORY)
            log.info("keyframe %d: no lidar step held for %.0f s; the last %d steps are the hold's reference now",
                     k, stamp - self._last_held_stamp, len(self._translation_strength))
            self._last_held_stamp = stamp
        self._every_strength.append(strength)
        recent = list(self._translation_strength)
        median = float(np.median(recent)) if len(recent) >= 3 else 0.0
        of_median = strength / median if median > 0.0 else 1.0  # no reference yet: it holds
        if median > 0.0:
            self.hold_shares.append(of_median)
        weak_below = min(self.weak_lidar_ratio * DEGENERATE_EXIT_FACTOR, 1.0)
        if of_median >= weak_below:
            self._translation_strength.append(strength)
            self._last_held_stamp = stamp
            return False, None
        degenerate = direction is not None and (of_median < self.weak_lidar_ratio or self._degenerate(k - 1))
        self.weak_lidar[k] = {"reason": "degenerate" if degenerate else "weak", "of_recent_median": round(of_median, 3),
                              "direction": None if direction is None else np.round(direction, 3).tolist()}
        return True, direction if degenerate else None

    def hold_summary(self) -> dict:
        """How the keyframe steps held against the recent median (``_weak_lidar``): the share's
        smallest, 5th percentile and median, and the weak / degenerate step counts."""
        reasons = [step["reason"] for step in self.weak_lidar.values()]
        shares = np.asarray(self.hold_shares)
        quantiles = {} if not shares.size else {"min": round(float(shares.min()), 4),
                                                "p5": round(float(np.percentile(shares, 5)), 4),
                                                "median": round(float(np.median(shares)), 4)}
        return {"steps_measured": int(shares.size), "share_of_recent_median": quantiles,
                "weak": reasons.count("weak"), "degenerate": reasons.count("degenerate"),
                "frame_gaps": reasons.count("frame gap")}

    def _camera_step(self, previous: Keyframe, keyframe: Keyframe) -> tuple[np.ndarray, np.ndarray] | None:
        """The camera's motion between two keyframes and its information (None where it did not
        see the step: ``camera_steps_missed``)."""
        seen = self.camera.edge(previous.stamp, keyframe.stamp)
        if seen is None:
            self.camera_steps_missed.append(keyframe.id)
        return seen

    def _motion_by_others(self, keyframe: Keyframe, stamp: float) -> tuple[np.ndarray | None, str | None]:
        """The lidar's motion from ``keyframe`` to ``stamp`` as the camera measures it, else as the
        IMU predicts it from the graph's estimate of the keyframe; and which did ((None, None):
        neither)."""
        if self.camera is not None:
            seen = self.camera.edge(keyframe.stamp, stamp)
            if seen is not None:
                return seen[0], "camera"
        if self.imu_chain is not None:
            predicted = self.imu_chain.predicted_motion(keyframe, stamp)
            if predicted is not None:
                return predicted, "imu"
        return None, None

    def motion_since_newest(self, stamp: float) -> np.ndarray | None:
        """The lidar's motion from the newest keyframe to ``stamp`` as the camera or the IMU
        measures it (``_motion_by_others``); None where neither does."""
        return self._motion_by_others(self.keyframes[-1], stamp)[0]

    def _candidates(self, k: int) -> list[Candidate]:
        candidates = self.places.candidates(k, self._keyframe_positions(k), self.graph.pose)
        return [candidate for candidate in candidates if not self._degenerate(candidate.old)]

    def _keyframe_positions(self, k: int) -> np.ndarray:
        """Positions of keyframes 0..k in the graph's estimate (k: not solved yet, its
        prediction), all read again every ``POSITIONS_FULL_READ_KEYFRAMES`` keyframes. In between
        a loop's correction reaches the older ones only at the next full read (the radius search
        backs up the descriptors: 1 of the 400 s simulator drive's 295 candidates)."""
        if k - self._positions_read_at >= POSITIONS_FULL_READ_KEYFRAMES:
            estimate = self.graph.estimate()
            self._positions = np.stack([estimate[i][:3, 3] for i in range(k + 1)])
            self._positions_read_at = k
        elif len(self._positions) <= k:
            self._positions[-1] = self.graph.pose(len(self._positions) - 1)[:3, 3]  # solved since its prediction
            newest = [self.graph.pose(i)[:3, 3] for i in range(len(self._positions), k + 1)]
            self._positions = np.vstack([self._positions, newest])
        return self._positions

    def _try_loop(self, candidate: Candidate) -> Edge:
        """Verify a candidate; the edge goes into the graph when accepted, else into ``rejected``."""
        self.stats.candidates += 1
        self.stats.by_source[candidate.source] += 1
        half = self.config.submap_keyframes // 2
        source = self._submap(candidate.new, self.config.submap_keyframes - 1, 0)
        target = self._submap(candidate.old, half, half)
        result = verify_loop(source, target, candidate.T_old_new_guess, self.verify_params)
        self.stats.verified += 1
        details = {"source": candidate.source, "fitness": result.quality.fitness,
                   "inlier_rmse": result.quality.inlier_rmse, "reason": result.reason,
                   "descriptor_distance": candidate.descriptor_distance}
        edge = Edge(candidate.old, candidate.new, "loop", result.T_target_source, result.quality.information,
                    robust=None if self.config.robust_kernel == RobustKernel.none else self.config.robust_kernel.value,
                    robust_param=self.config.robust_param,
                    accepted=result.accepted, info=details)
        if result.accepted:
            self.stats.accepted += 1
            self.graph.add_edge(edge)
            log.info("loop %d -> %d accepted (%s, fitness %.2f, rmse %.3f m)", candidate.old, candidate.new,
                     candidate.source, result.quality.fitness, result.quality.inlier_rmse)
        else:
            self.stats.rejected += 1
            self.graph.rejected.append(edge)
            log.debug("loop %d -> %d rejected: %s", candidate.old, candidate.new, result.reason)
        return edge

    def add_loop_edge(self, edge: Edge) -> None:
        """An externally made loop edge (tests inject false loops this way)."""
        self.graph.add_edge(edge)
        self.graph.update()

    def finish(self, odometry: Trajectory,
               step_done: Callable[[str], None] | None = None) -> dict[int, np.ndarray]:
        """The final batch over the whole graph (``PoseGraph.optimize_batch``), solved again with
        the GPS factors when there are fixes (``odometry``: every scan's odometry pose, which
        carries each fix onto a keyframe); optimised ``T_world_lidar`` per keyframe id.
        ``step_done(name)`` after each of the batch's steps (``gps_`` before the second's)."""
        if not self.keyframes:
            return {}
        if self.imu_chain is not None:
            self.imu_chain.add(self.keyframes, final=True)  # the keyframes a streamed IMU had not reached yet
        self.initialization = self.graph.global_guess(self.initialization_choice.value)
        poses = self.graph.optimize_batch(self.solver.final_iterations, step_done)
        if self.gps is None:
            return poses
        return self._with_gps(poses, odometry, None if step_done is None else lambda name: step_done(f"gps_{name}"))

    def _with_gps(self, poses: dict[int, np.ndarray], odometry: Trajectory,
                  step_done: Callable[[str], None] | None) -> dict[int, np.ndarray]:
        """The batch solved again with the GPS factors of the fixes inside the keyframes' span."""
        stamps = np.array([k.stamp for k in self.keyframes])
        ids = [k.id for k in self.keyframes]
        try:
            made = gps_factors(stamps, ids, np.stack([k.T_world_lidar for k in self.keyframes]),
                               np.stack([poses[i] for i in ids]), odometry, self.gps)
        except ValueError as exc:
            log.warning("no GPS factors: %s", exc)
            self.gps_summary = {"skipped": str(exc)}
            return poses
        for n, factor in enumerate(made.factors):
            self.graph.add_factor("gps", factor, {} if n else {T_GPS_WORLD: gtsam.Pose3(made.T_gps_world)})
        self.gps_fixes = made.fixes
        poses = self.graph.optimize_batch(self.solver.final_iterations, step_done)
        self.T_gps_world = self.graph.extra_value(T_GPS_WORLD).matrix()
        values = self.graph.values()
        residual = np.array([np.linalg.norm(f.unwhitenedError(values)) for f in made.factors])
        self.gps_summary = {"factors": len(made.factors), "gated": int(made.gated.size),
                            "residual_rms_m": float(np.sqrt(np.mean(residual**2))),
                            "residual_max_m": float(residual.max()), "T_gps_world": self.T_gps_world.tolist()}
        log.info("GPS factors: %d fixes (%d gated), residual rms %.3f m", len(made.factors), made.gated.size,
                 self.gps_summary["residual_rms_m"])
        return poses
