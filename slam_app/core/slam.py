"""The lidar SLAM core: scans and IMU samples in, odometry poses, keyframes, loops and the
optimised trajectory out. Holds no run directory, reads and writes no files, keeps no clocks or
metrics: the pipeline in ``slam_app.pipelines.lidar`` does that around it.

A record flows as: ``register(scan)`` (odometry, with the IMU's rotation as the motion guess
when ``lidar.imu_prediction``) -> ``commit(scan, registration)`` (keyframe decision; a keyframe
goes to the pose graph: odometry edge, IMU factor, loop search) -> ``SlamStep``. ``process``
does both; ``finish`` runs the final batch optimisation.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace

import numpy as np

from slam_app.choices import OdometryKind
from slam_app.config import SlamConfig
from slam_app.core.keyframe_backend import KeyframeBackend
from slam_app.core.keyframe_scans import KeyframeScans
from slam_app.errors import InputError, ScanError
from slam_app.graph.gps_factors import GpsFixFactor, GpsLink
from slam_app.graph.imu_factors import LidarImu
from slam_app.graph.pose_graph import Edge, PoseGraph
from slam_app.imu.preintegration import integrate_rotation
from slam_app.lidar.imu_deskew import ImuDeskewed, imu_deskewed
from slam_app.lidar.interface import OdometryStep
from slam_app.lidar.keyframes import KeyframeSelector
from slam_app.lidar.odometry import make_odometry
from slam_app.lidar.scan_gaps import gap_scale, scaled_motion
from slam_app.lidar.sweep_times import with_sweep_times
from slam_app.loop.descriptors import scan_context, scan_context_params
from slam_app.pointcloud import as_stored, transformed, voxel_downsample
from slam_app.trajectory import Trajectory
from slam_app.types import ImuBatch, Keyframe, LidarScan
from slam_app.vio.camera_edges import CameraMotion

#: Older keyframe scans read back and kept in RAM (loop candidates revisit their neighbours).
KEYFRAME_SCANS_CACHED = 64


@dataclass(frozen=True, eq=False)
class SlamStep:
    """What one scan did: its odometry pose at the scan stamp, whether per-point times deskewed
    it, the keyframe it became (or None; with its points, for the caller to store) and the loop
    edges accepted with that keyframe;
    ``first_keyframe_again``: keyframe 0 with the points the odometry deskewed again (see
    ``OdometryStep.first_scan_again``), to store in its place."""

    scan_index: int
    stamp: float
    T_world_lidar: np.ndarray
    deskewed: bool
    keyframe: Keyframe | None = None
    loops: list[Edge] = field(default_factory=list)
    first_keyframe_again: Keyframe | None = None


@dataclass(frozen=True, eq=False)
class SlamResult:
    """The end of a run: the odometry and the optimised (per scan, corrected with its keyframe)
    trajectories, the optimised keyframe poses, the pose graph (None when ``graph.enabled`` is
    off), the IMU factors as ``imu`` edges and, when GPS factors were in the final batch, the
    odometry world's pose in the GPS frame they estimated with it and what each factor says."""

    odometry: Trajectory
    trajectory: Trajectory
    keyframe_poses: dict[int, np.ndarray]
    graph: PoseGraph | None
    imu_edges: list[Edge]
    T_gps_world: np.ndarray | None = None
    gps_fixes: list[GpsFixFactor] = field(default_factory=list)  # the GPS factors, what each says


class LidarSlam:
    """One lidar (+ IMU) SLAM estimate, fed scan by scan.

    A scan after a frame gap (or the one after that) starts from the motion guess scaled to its
    own step (``lidar/scan_gaps.py``); ``summary`` counts them.

    ``imu``: the IMU's calibration and samples, when the recording has both; its factors go into
    the graph with ``graph.imu_factors``, its rotation seeds the odometry with
    ``lidar.imu_prediction``. Samples must arrive (``add_imu``) before the scans they span: a
    keyframe step they do not cover gets no IMU factor. ``camera``: the camera's motion, as edges
    between keyframes and as the odometry's start after a frame gap (``graph.camera_factors``).
    """

    _gap_scans = 0  # scans whose motion guess was scaled (a class default: checkpoints from before it)
    _imu_deskewed = 0  # scans deskewed with the IMU's rotation (the same)
    _camera_guesses = 0  # scans after a frame gap that started from the camera's motion (the same)
    _degenerate_guesses = 0  # scans in a degenerate stretch that started from the camera's / IMU's motion (the same)
    camera: CameraMotion | None = None  # (the same)
    _gap_since_keyframe = False  # a frame gap since the last keyframe (the same)
    # (time, pose) of the frame the last two registrations measured, for IMU deskewing (the same)
    _registered_frames: tuple = ()
    _registered_frame: tuple | None = None  # the one ``register`` made, until ``commit`` keeps it

    def __init__(self, config: SlamConfig, imu: LidarImu | None = None, gps: GpsLink | None = None,
                 camera: CameraMotion | None = None) -> None:
        self.config = config
        self.imu = imu
        self.camera = camera if config.graph.enabled and config.graph.camera_factors else None
        # the newest keyframes' scans for the odometry edge and the place descriptor's submap
        self.scans = KeyframeScans(newest_held=config.loop.submap_keyframes + 1, cached=KEYFRAME_SCANS_CACHED)
        self.odometry = make_odometry(config.lidar)
        self.selector = KeyframeSelector(config.keyframes.distance_m, config.keyframes.angle_deg)
        self.backend: KeyframeBackend | None = None
        if config.graph.enabled:
            imu_factors = imu if config.graph.imu_factors else None
            solver = config.graph.with_imu if imu_factors is not None else config.graph.lidar_only
            self.backend = KeyframeBackend(config.loop, solver, self.scans, config.lidar.effective_voxel_size(),
                                           imu_factors,
                                           config.graph.initialization, config.graph.gnc_inlier_probability,
                                           config.graph.with_imu.gravity_window_s,
                                           config.graph.with_imu.measure_gyro,
                                           gps if config.graph.gps_factors else None,
                                           self.camera, config.graph.camera.edges == "every_keyframe",
                                           config.graph.weak_lidar_ratio)
        self._stamps: list[float] = []
        self._poses: list[np.ndarray] = []
        self._keyframes: list[Keyframe] = []
        self._keyframe_of_scan: list[int] = []

    # what has been estimated so far ------------------------------------------------------
    @property
    def stamps(self) -> list[float]:
        return self._stamps

    @property
    def poses(self) -> list[np.ndarray]:
        """Odometry ``T_world_lidar`` of every registered scan (do not modify)."""
        return self._poses

    @property
    def keyframes(self) -> list[Keyframe]:
        """The keyframes so far, without their points (``keyframe_points``)."""
        return self._keyframes

    def keyframe_points(self, keyframe_id: int) -> np.ndarray:
        """A keyframe's points in its lidar frame (do not modify)."""
        return self.scans.points(keyframe_id)

    def keyframe_scans(self, keyframe_ids: list[int] | None = None) -> Iterator[np.ndarray]:
        """The points of ``keyframe_ids`` (default: every keyframe) in order, one at a time,
        without filling the read-back cache (the final map, the live viewer)."""
        return self.scans.each([k.id for k in self._keyframes] if keyframe_ids is None else keyframe_ids)

    def read_keyframe_scans_back(self, read: Callable[[int], np.ndarray]) -> None:
        """The caller stores every keyframe's scan (``SlamStep.keyframe``, before the next
        keyframe) and ``read(id)`` gives it back: from now on the core keeps only the newest in
        RAM and reads an older one back when a loop candidate or the final map needs it."""
        self.scans.read_back_with(read)

    def trajectory(self) -> Trajectory:
        """The odometry trajectory so far."""
        if not self._poses:
            return Trajectory(np.empty(0), np.empty((0, 4, 4)))
        return Trajectory(np.asarray(self._stamps), np.stack(self._poses))

    # records in ---------------------------------------------------------------------------
    def add_imu(self, batch: ImuBatch) -> None:
        """IMU samples (on the lidar clock, after every earlier sample); ignored without ``imu``."""
        if self.imu is not None:
            self.imu.samples.append(batch)

    def register(self, scan: LidarScan) -> OdometryStep:
        """The odometry half of ``process``: raises InputError when the stamp does not follow the
        last scan's, ScanError (state unchanged) when the scan cannot be used."""
        if self._stamps and scan.stamp <= self._stamps[-1]:
            raise InputError(scan.source, f"scan stamp {float(scan.stamp)!r} is not after the previous "
                                          f"scan's {float(self._stamps[-1])!r} (timestamps go backwards)")
        scan = with_sweep_times(scan, self.config.lidar.sweep_times)
        guess = self.odometry.motion_guess()
        by_imu = self._deskewed_with_imu(scan) if self.config.lidar.deskew else None
        if by_imu is not None:
            scan = by_imu.scan  # at the sweep's middle: the odometry registers the middle's pose
        changed = False
        # a frame gap (or the step after one): the guess over this scan's own step; not for a
        # scan with point times, which KISS-ICP and GenZ-ICP deskew with that same motion (a
        # sweep still lasts one period)
        deskewed = self.config.lidar.deskew and scan.times is not None
        gap = gap_scale(self._stamps, scan.stamp)
        scale = gap if self.config.lidar.gap_scaled_guess and not deskewed else None
        if scale is not None:
            self.odometry.set_motion_guess(scaled_motion(guess, scale))
            changed = True
        by_camera = self._camera_gap_guess(scan.stamp, deskewed) if gap is not None else None
        if by_camera is not None:
            self.odometry.set_motion_guess(by_camera)
            changed = True
        # while the lidar is degenerate (every scan a keyframe) its constant velocity is its own
        # wrong motion: the camera's or IMU's over this one sweep replaces it
        by_others = (self.backend.motion_since_newest(scan.stamp)
                     if gap is None and self.backend is not None and self.backend.lidar_degenerate else None)
        if by_others is not None:
            self.odometry.set_motion_guess(by_others)
            changed = True
        if (self.imu is not None and self.config.lidar.imu_prediction and self._stamps
                and self.config.lidar.odometry in (OdometryKind.kiss, OdometryKind.genz)):  # LOAM / hybrid: their own
            changed = self._seed_rotation_from_imu(self._stamps[-1], scan.stamp) or changed
        try:
            step = self.odometry.register(scan)
        except ScanError:
            if changed:  # the scan is skipped: the next one starts from the guess as it was
                self.odometry.set_motion_guess(guess)
            raise
        self._gap_scans += scale is not None
        self._camera_guesses += by_camera is not None
        self._degenerate_guesses += by_others is not None
        self._gap_since_keyframe = self._gap_since_keyframe or (gap is not None and gap > 1)
        registered = (step.stamp, step.T_world_lidar)
        if by_imu is not None:  # the pose and points carried back from the sweep's middle to the stamp
            self._imu_deskewed += 1
            registered = (step.stamp + by_imu.middle_s, step.T_world_lidar)
            T = by_imu.T_stamp_middle
            step = replace(step, T_world_lidar=step.T_world_lidar @ np.linalg.inv(T), deskewed=True,
                           points=transformed(step.points, T),
                           points_downsampled=None if step.points_downsampled is None else
                           transformed(step.points_downsampled, T))
        self._registered_frame = registered
        return step

    def commit(self, scan: LidarScan, registration: OdometryStep) -> SlamStep:
        """The second half of ``process``: the keyframe decision and, for a keyframe, the pose graph."""
        self._stamps.append(registration.stamp)
        self._poses.append(registration.T_world_lidar)
        frame = self._registered_frame or (registration.stamp, registration.T_world_lidar)
        self._registered_frames = (*self._registered_frames, frame)[-2:]
        self._registered_frame = None
        first_again = None
        if registration.first_scan_again is not None:
            first_again = self._first_keyframe_again(registration.first_scan_again)
        keyframe = None
        loops: list[Edge] = []
        # while the lidar is degenerate its odometry's motion cannot space the keyframes: every
        # scan is one, so that the IMU and camera carry each step (without them: as before)
        degenerate = (self.backend is not None and self.backend.lidar_degenerate
                      and self.backend.carries_degenerate_steps)
        if self.selector.is_keyframe(registration.T_world_lidar, every_scan=degenerate):
            keyframe = Keyframe(len(self._keyframes), scan.index, registration.stamp, registration.T_world_lidar,
                                self._keyframe_points(registration))
            self.scans.add(keyframe.id, keyframe.points)
            self._keyframes.append(replace(keyframe, points=None))
            if self.backend is not None:
                loops = self.backend.add_keyframe(self._keyframes[-1], self._gap_since_keyframe)
            self._gap_since_keyframe = False
        self._keyframe_of_scan.append(len(self._keyframes) - 1)
        return SlamStep(scan.index, registration.stamp, registration.T_world_lidar, registration.deskewed,
                        keyframe, loops, first_again)

    def process(self, scan: LidarScan) -> SlamStep:
        return self.commit(scan, self.register(scan))

    def add_loop_edge(self, edge: Edge) -> None:
        """An externally made loop edge (tests inject false loops this way); needs the graph."""
        if self.backend is None:
            raise ValueError("graph.enabled is off: there is no pose graph to add a loop edge to")
        self.backend.add_loop_edge(edge)

    # estimates out ------------------------------------------------------------------------
    def finish(self, step_done: Callable[[str], None] | None = None) -> SlamResult:
        """The final batch optimisation (when there is a graph) and every scan's corrected pose,
        then the IMU factors as edges. ``step_done(name)`` is called after each of the batch's
        steps (``batch_gnc``, ``batch_lm_cholesky``, ``batch_lm_qr``: those that ran,
        ``PoseGraph.optimize_batch``; ``batch_gps_...`` for the second batch with GPS factors),
        then with ``batch`` once the corrected poses are made too, before the IMU edges (when
        there is a graph: else there is none of them)."""
        odometry = self.trajectory()
        if self.backend is None:
            return SlamResult(odometry, odometry, {k.id: k.T_world_lidar for k in self._keyframes}, None, [])
        keyframe_poses = self.backend.finish(odometry, None if step_done is None else
                                             lambda name: step_done(f"batch_{name}"))
        corrected = self._corrected(odometry, keyframe_poses)
        if step_done is not None:
            step_done("batch")
        chain = self.backend.imu_chain
        imu_edges = chain.export_edges() if chain is not None else []
        return SlamResult(odometry, corrected, keyframe_poses, self.backend.graph, imu_edges,
                          self.backend.T_gps_world, self.backend.gps_fixes)

    def place_descriptors(self) -> np.ndarray:
        """One Scan Context descriptor per keyframe (K, rings, sectors): the loop search's (of
        ``loop.submap_keyframes`` keyframes each) when it ran, else of each keyframe's own scan."""
        if self.backend is not None and len(self.backend.places.descriptors) == len(self._keyframes):
            descriptors = self.backend.places.descriptors
        else:
            params = scan_context_params(self.config.loop)
            descriptors = [scan_context(points, params) for points in self.keyframe_scans()]
        loop = self.config.loop
        return np.stack(descriptors) if descriptors else np.empty((0, loop.sc_rings, loop.sc_sectors))

    def summary(self) -> dict:
        """The odometry's, the loops' and the graph's counters (for metrics.json)."""
        data = {"odometry": {**self.odometry.summary(), "gap_scaled_guesses": self._gap_scans,
                             "camera_gap_guesses": self._camera_guesses,
                             "degenerate_guesses": self._degenerate_guesses,
                             "imu_deskewed": self._imu_deskewed}}
        if self.backend is not None:
            graph = self.backend.graph
            edges_by_kind: dict[str, int] = {}
            for edge in graph.edges:
                edges_by_kind[edge.kind] = edges_by_kind.get(edge.kind, 0) + 1
            data["loops"] = self.backend.stats.as_dict()
            data["graph"] = {"nodes": len(graph.nodes), "edges": edges_by_kind, "solver_failures": graph.failures,
                             "isam_switched_to_qr": graph.isam_switched_to_qr, "batch_steps": graph.batch_steps}
            if self.backend.initialization:
                data["graph"]["final_batch_start"] = self.backend.initialization
            if self.backend.gps_summary is not None:
                data["graph"]["gps"] = self.backend.gps_summary
            data["graph"]["weak_lidar_steps"] = {str(k): v for k, v in self.backend.weak_lidar.items()}
            data["graph"]["lidar_hold"] = self.backend.hold_summary()
            if self.backend.camera is not None:
                data["graph"]["camera"] = {
                    "edges": self.config.graph.camera.edges,
                    "steps": [edge.j for edge in graph.edges if edge.kind == "camera"],
                    "steps_missed": self.backend.camera_steps_missed}
            chain = self.backend.imu_chain
            if chain is not None:
                data["graph"]["imu_factors"] = chain.factors
                data["graph"]["imu_steps_without_imu"] = chain.skipped
                data["graph"]["imu_gap_keyframes"] = list(chain.gap_keyframes)  # the lidar carried these steps
                if chain.params is not None and self._keyframes:
                    bias = chain.latest_bias()
                    data["graph"]["imu"] = {
                        "first_keyframe": chain.first, "gyro_calibration": chain.calibration,
                        "gravity_world": np.asarray(chain.gravity_world).tolist(),  # odometry world, m/s^2
                        "last_bias": {"accel": np.asarray(bias.accelerometer()).tolist(),
                                      "gyro": np.asarray(bias.gyroscope()).tolist()}}
        return data

    # inside ------------------------------------------------------------------------------
    def _keyframe_points(self, registration: OdometryStep) -> np.ndarray:
        voxel = self.config.keyframes.voxel_size
        if voxel is None and registration.points_downsampled is not None:
            points = registration.points_downsampled
        else:
            points = voxel_downsample(registration.points, voxel or self.config.lidar.effective_voxel_size() / 2)
        return as_stored(points)  # map == rebuilt map

    def _first_keyframe_again(self, first: OdometryStep) -> Keyframe:
        """Keyframe 0 (the first scan's; the only one so far) with the points of ``first``."""
        if len(self._keyframes) != 1 or not np.array_equal(first.T_world_lidar, self._keyframes[0].T_world_lidar):
            raise ValueError("the first scan again comes with the second scan, while keyframe 0 is the only one")
        points = self._keyframe_points(first)
        self.scans.replace(0, points)
        if self.backend is not None:
            self.backend.replace_first_keyframe()
        return replace(self._keyframes[0], points=points)

    def T_lidar_imu(self) -> np.ndarray | None:
        """The IMU's pose in the lidar frame in use: the calibration's, or for an uncalibrated
        IMU the IMU chain's estimate (None before it has one, or without an IMU)."""
        if self.imu is None:
            return None
        chain = self.backend.imu_chain if self.backend is not None else None
        if chain is not None and (self.imu.calibrated or chain.params is not None):
            return chain.T_lidar_imu.copy()
        return self.imu.T_lidar_imu.copy() if self.imu.calibrated else None

    def _imu_state(self) -> tuple[np.ndarray, np.ndarray | None, float] | None:
        """What the IMU's own rotations need: ``R_lidar_imu`` (:meth:`T_lidar_imu`), the gyro
        bias (None before the IMU chain starts) and the clock offset the chain uses; None while
        there is no rotation to use."""
        T_lidar_imu = self.T_lidar_imu()
        if T_lidar_imu is None:
            return None
        chain = self.backend.imu_chain if self.backend is not None else None
        if chain is None:
            return T_lidar_imu[:3, :3], None, 0.0
        bias = chain.latest_bias().gyroscope() if chain.params is not None else None
        return T_lidar_imu[:3, :3], bias, chain.clock_offset_s

    def _deskewed_with_imu(self, scan: LidarScan) -> ImuDeskewed | None:
        """``lidar.imu_deskew``: the scan deskewed with the gyro's rotation and the last step's
        velocity; None without an IMU (or its rotation), point times or samples over the sweep,
        and for the first two scans: the odometry deskews those itself, the first again once the
        second gives the motion (with no velocity yet, the first scan's map would keep a sweep's
        worth of the motion)."""
        if self.imu is None or not self.config.lidar.imu_deskew or scan.times is None \
                or len(self._registered_frames) < 2:
            return None
        state = self._imu_state()
        if state is None:
            return None
        R_lidar_imu, bias, offset = state
        # the velocity between the frames the last two registrations measured (a sweep's middle
        # where the IMU deskewed it), in the last lidar frame: not the stamp poses, which the
        # velocity itself carried back from the middles (fed back, it would oscillate), nor the
        # odometry's motion guess, whose span moves with where a backend holds its pose
        (t_a, T_a), (t_b, T_b) = self._registered_frames
        velocity = self._poses[-1][:3, :3].T @ (T_b[:3, 3] - T_a[:3, 3]) / max(t_b - t_a, 1e-3)
        return imu_deskewed(scan, self.imu.imu, R_lidar_imu, velocity, bias, offset)

    def _camera_gap_guess(self, stamp: float, deskewed: bool) -> np.ndarray | None:
        """For a scan after a frame gap (the lidar stopped, scans were dropped), or the one after
        it, the camera's motion over the step, where it saw it: the odometry starts there instead
        of from a constant velocity carried across the gap. Not for KISS-ICP / GenZ-ICP on scans
        with point times, which deskew one sweep with the guess's motion."""
        if self.camera is None:
            return None
        if deskewed and self.config.lidar.odometry in (OdometryKind.kiss, OdometryKind.genz):
            return None
        seen = self.camera.edge(self._stamps[-1], stamp)
        return None if seen is None else seen[0]

    def _seed_rotation_from_imu(self, t0: float, t1: float) -> bool:
        """Replace the odometry's rotation guess over [t0, t1] by the gyro's (bias from the pose
        graph's IMU chain once it has one); whether it did (the samples cover the step)."""
        state = self._imu_state()
        if state is None:
            return False
        R_li, bias, offset = state
        if not self.imu.samples.covers(t0 + offset, t1 + offset):
            return False
        R_imu = integrate_rotation(self.imu.imu, t0 + offset, t1 + offset, bias)
        guess = self.odometry.motion_guess()
        guess[:3, :3] = R_li @ R_imu @ R_li.T
        self.odometry.set_motion_guess(guess)
        return True

    def _corrected(self, odometry: Trajectory, optimized: dict[int, np.ndarray]) -> Trajectory:
        """Every scan pose moved with the correction of its keyframe:
        ``T_opt(kf) @ inv(T_odom(kf)) @ T_odom(scan)``."""
        corrections = {k.id: optimized[k.id] @ np.linalg.inv(k.T_world_lidar) for k in self._keyframes}
        poses = np.stack([corrections[kf] @ T for kf, T in zip(self._keyframe_of_scan, odometry.poses)])
        return Trajectory(odometry.stamps, poses)
