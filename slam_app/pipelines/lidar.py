"""`slam-app map` on a recording with lidar: streams the data set's records through the core
(``slam_app.core.slam.LidarSlam``) and writes the run directory.

Owns no math: the estimate is the core's, the map is ``mapping.py``'s, metrics are
``evaluation.py``'s, the on-disk layout is ``session.py``'s and the lifecycle (config first,
``INCOMPLETE``, partial outputs on failure) is ``lifecycle.py``'s.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from contextlib import closing
from dataclasses import dataclass, field, replace

import numpy as np

from slam_app import __version__
from slam_app.config import SlamConfig
from slam_app.core import checkpoint
from slam_app.core.slam import LidarSlam, SlamResult
from slam_app.datasets.base import Dataset, StreamItem
from slam_app.errors import InputError, ScanError
from slam_app.evaluation import evaluate
from slam_app.graph.georeference import georeference
from slam_app.graph.gps_factors import GpsLink
from slam_app.graph.gps_ins import calibrate_bias_walk
from slam_app.graph.imu_factors import LidarImu
from slam_app.graph.io import format_g2o, gps_json, graph_json
from slam_app.graph.pose_graph import Edge
from slam_app.imu.lidar_imu_alignment import align_over_gap_free_span
from slam_app.imu.samples import ImuSamples
from slam_app.jsonio import to_json
from slam_app.mapping import build_map, write_map_ply
from slam_app.pipelines.allocator import fix_malloc_thresholds, fixed_earlier
from slam_app.pipelines.gps_ins import gps_ins_settings
from slam_app.pipelines.lifecycle import run_lifecycle
from slam_app.pipelines.memory import MemoryLog, peak_rss_mb
from slam_app.pipelines.prefetch import read_ahead
from slam_app.pipelines.profile import ProfiledConfig, profile_config
from slam_app.session import CHECKPOINT, RunDirectory
from slam_app.trajectory import Trajectory
from slam_app.types import MEMS_DATASHEET_NOISE, ImuBatch, LidarScan
from slam_app.vio.camera_edges import CameraOdometry, CameraUnusable, stereo_camera_motion

log = logging.getLogger(__name__)
#: The largest share of the run's time that checkpoints may take (see ``maybe_checkpoint``).
CHECKPOINT_MAX_SHARE = 0.02

ProgressCallback = Callable[[int], None]


@dataclass
class StageTimer:
    total_s: dict[str, float] = field(default_factory=dict)

    def add(self, stage: str, seconds: float) -> None:
        self.total_s[stage] = self.total_s.get(stage, 0.0) + seconds

    def as_ms(self, scans: int) -> dict:
        return {stage: {"total_ms": 1e3 * t, "per_scan_ms": 1e3 * t / max(scans, 1)}
                for stage, t in self.total_s.items()}


def timed_records(stream: Iterable[StreamItem], timer: StageTimer) -> Iterator[StreamItem]:
    """The records of a data set's stream, read ahead (``prefetch.py``: in a forked process);
    the time spent waiting for each added to ``load``."""
    with closing(read_ahead(stream)) as records:
        while True:
            t0 = time.perf_counter()
            item = next(records, None)
            timer.add("load", time.perf_counter() - t0)
            if item is None:
                return
            yield item


def lidar_imu_link(dataset: Dataset) -> LidarImu | None:
    """The recording's IMU samples with what lidar-inertial needs (noise, T_base_lidar), else
    None; for a recording that streams an IMU it has no calibration for (a bag), an
    uncalibrated link (``LidarImu.calibrated``: data-sheet noise, the rotation and clock offset
    estimated by the IMU chain) that the stream's samples fill."""
    calibration = dataset.calibration
    if dataset.imu is None or calibration is None or calibration.imu_noise is None or calibration.T_base_lidar is None:
        if dataset.streams_imu and dataset.imu is None:
            return LidarImu(MEMS_DATASHEET_NOISE, np.eye(4), ImuSamples(), calibrated=False)
        return None
    T_base_imu = calibration.T_base_imu if calibration.T_base_imu is not None else np.eye(4)
    return LidarImu(calibration.imu_noise, np.linalg.inv(calibration.T_base_lidar) @ T_base_imu,
                    ImuSamples(dataset.imu))


def gps_link(dataset: Dataset, default_sigma_m: float) -> GpsLink | None:
    """The recording's GPS fixes with the antenna in the lidar frame (its lever arm is in the
    IMU's, the calibration's base) and their sigma (the manifest's, else ``default_sigma_m``), else None."""
    calibration = dataset.calibration
    if dataset.gps is None or calibration is None or calibration.T_base_lidar is None:
        return None
    lever = np.zeros(3) if calibration.gps_lever_arm is None else calibration.gps_lever_arm
    T_lidar_base = np.linalg.inv(calibration.T_base_lidar)
    return GpsLink(dataset.gps, T_lidar_base[:3, :3] @ lever + T_lidar_base[:3, 3],
                   calibration.gps_sigma_m or default_sigma_m)


def camera_odometry(dataset: Dataset, config: SlamConfig, start: int, max_frames: int | None
                    ) -> tuple[CameraOdometry | None, dict | None]:
    """The recording's stereo camera as motion for the lidar graph (``graph.camera_factors``):
    stereo VO over the camera frames of the scans to be mapped (``start`` / ``max_frames``; all
    of them where the scan stamps are not known ahead), and what it did for metrics.json; (None,
    None) without a camera, (None, why) where its VO cannot run (a warning: the lidar maps
    without it)."""
    tracks, calibration = dataset.stereo_tracks, dataset.calibration
    if tracks is None or not (config.graph.enabled and config.graph.camera_factors):
        return None, None
    if calibration is None or calibration.T_base_lidar is None:
        raise InputError(dataset.path, "the camera stream needs the lidar's place in the base frame (T_imu_lidar)")
    scan_stamps = dataset.lidar_stamps()
    mapped = None if scan_stamps is None else scan_stamps[start:None if max_frames is None else start + max_frames]
    first_s, last_s = (-np.inf, np.inf) if mapped is None or not mapped.size else (float(mapped[0]), float(mapped[-1]))
    settings = config.graph.camera
    try:
        made = stereo_camera_motion(tracks, np.linalg.inv(calibration.T_base_lidar), first_s, last_s,
                                    settings.stamp_tolerance_s, settings.max_span_s)
    except CameraUnusable as exc:  # the lidar maps without it
        log.warning("%s: mapping without the camera: %s", tracks.source, exc)
        return None, {"source": tracks.source, "unused": str(exc)}
    log.info("camera: stereo VO over %d frames in %d stretch(es) (%.1f s)", made.summary["frames"],
             len(made.summary["segments"]), made.summary["seconds"])
    return made, made.summary


def calibrated_imu_link(dataset: Dataset, config: SlamConfig) -> tuple[LidarImu | None, dict | None]:
    """:func:`lidar_imu_link`, with the IMU's bias random walks scaled to what its GPS-INS
    innovations are consistent with when the recording has GPS (``graph.with_imu.bias_walk_from_gps``,
    :func:`calibrate_bias_walk` over the recording's whole IMU and GPS); and what was done, for
    metrics.json (None: nothing to report). An uncalibrated IMU is left out (None) when no IMU
    chain would estimate its rotation (``graph.enabled`` or ``graph.imu_factors`` off)."""
    link = lidar_imu_link(dataset)
    if link is not None and not link.calibrated and not (config.graph.enabled and config.graph.imu_factors):
        return None, None
    if link is None or not config.graph.imu_factors:
        return link, None
    if not link.calibrated:
        log.warning("%s: the IMU has no calibration: its noise is a MEMS data sheet's, its rotation to "
                    "the lidar and its clock offset are estimated from the data, its lever arm taken as zero; "
                    "bind a calibration in a recording manifest (slam-app datasets)", dataset.path)
        return link, {"source": "no calibration: a MEMS data sheet's noise, rotation and clock estimated"}
    if dataset.gps is None or not config.graph.with_imu.bias_walk_from_gps:
        return link, {"source": "calibration (data sheet)"}
    started = time.perf_counter()
    try:
        walk, _ = calibrate_bias_walk(link.imu, dataset.gps, link.noise, gps_ins_settings(dataset.calibration,
                                                                                            config.gps_ins))
    except ValueError as exc:  # too few fixes, or an attitude they leave unobservable
        log.warning("%s: the IMU's bias walk stays the data sheet's: GPS-INS could not calibrate it: %s",
                    dataset.path, exc)
        return link, {"source": "calibration (data sheet)", "gps_ins_skipped": str(exc)}
    noise = replace(link.noise, gyro_random_walk=link.noise.gyro_random_walk * walk.factor,
                    accel_random_walk=link.noise.accel_random_walk * walk.factor)
    log.info("IMU bias random walks x%g of the data sheet's (GPS-INS innovations over %d fixes, %.1f s)",
             walk.factor, len(dataset.gps), time.perf_counter() - started)
    return replace(link, noise=noise), {
        "source": "calibration, bias walks scaled by GPS-INS", "bias_walk_factor": walk.factor,
        "mean_nis_tried": {str(k): v for k, v in walk.mean_nis.items()},
        "accel_random_walk": noise.accel_random_walk, "gyro_random_walk": noise.gyro_random_walk}


IMU_WAIT_S = 0.1  # a scan waits for streamed IMU samples this far past its sweep's end
MAX_WAITING_SCANS = 20  # ... unless this many scans wait (the IMU stopped): then they go on without


def _increasing_after(stamps: np.ndarray, last: float) -> np.ndarray:
    """Indices of the samples that keep the stamps increasing after ``last``: each kept sample
    is later than every one before it (a repeat, or header jitter back in time, is dropped)."""
    before = np.maximum.accumulate(np.concatenate([[last], stamps]))[:-1]
    return np.flatnonzero(stamps > before)


def _waits_for_imu(pending: deque[LidarScan | ScanError], newest_imu: float) -> bool:
    """Whether the oldest waiting scan still waits for streamed IMU samples: until they reach
    ``IMU_WAIT_S`` past its sweep's end, unless ``MAX_WAITING_SCANS`` wait (the IMU stopped)."""
    scan = pending[0]
    if not isinstance(scan, LidarScan) or len(pending) > MAX_WAITING_SCANS:
        return False
    sweep_end = scan.stamp + (float(scan.times.max()) if scan.times is not None and len(scan.times) else 0.0)
    return sweep_end + IMU_WAIT_S > newest_imu


class LidarMappingJob:
    """One lidar mapping run: the steps of ``execute`` and what the lifecycle needs on failure.

    ``resume``: go on from the run directory's checkpoint (the core's state at a keyframe and
    these counters); without one the run starts again from its first scan. Either way the
    write-ahead files are cut back to the point the run goes on from.
    """

    def __init__(self, dataset: Dataset, config: SlamConfig, run: RunDirectory, start: int = 0,
                 max_frames: int | None = None, on_scan: ProgressCallback | None = None,
                 inject_edges: list[Edge] | None = None, on_update: Callable[[LidarSlam], None] | None = None,
                 resume: bool = False, sensor_profile: dict | None = None) -> None:
        self.dataset = dataset
        self.config = config
        self.sensor_profile = sensor_profile or {"measured": False}
        self.run = run
        self.start = start
        self.max_frames = max_frames
        self.on_scan = on_scan
        self.on_update = on_update
        self.inject_edges = inject_edges or []
        self.scan_indices: list[int] = []
        self.register_ms: list[float] = []
        self.keyframe_ms: list[float] = []  # per scan: keyframe decision, pose graph and loops
        self.memory = MemoryLog()
        self.batch_steps_s: dict[str, float] = {}  # the final batch's steps (LidarSlam.finish), seconds each
        thresholds = config.run.malloc_thresholds_mb
        self.allocator = (fix_malloc_thresholds(thresholds[0] * 2**20, thresholds[1] * 2**20) if thresholds
                          else fixed_earlier() or {"fixed": False, "reason": "run.malloc_thresholds_mb is None"})
        self.skipped: list[dict] = []
        self.deskewed_scans = 0
        self.other_records = 0
        self.imu_unused: str | None = None  # why streamed IMU records went unused, once seen
        self.imu_disordered = 0  # streamed IMU samples dropped for going back in time
        self.imu_noise: dict | None = None  # where the IMU factors' noise came from
        self.camera: dict | None = None  # the camera's stereo VO, for metrics.json
        self.scans_seen = 0
        self.resumed: list[dict] = []
        self.timer = StageTimer()
        self.started = time.perf_counter()
        self.last_checkpoint = self.started
        self.checkpoint_s = 0.0
        saved = run.read_checkpoint() if resume else None
        if saved is None:
            link, self.imu_noise = calibrated_imu_link(dataset, config)
            camera, self.camera = camera_odometry(dataset, config, start, max_frames)
            if camera is not None:
                # the camera VO's own estimate of the lidar's poses, in its first lidar frame
                run.write_trajectory(camera.trajectory, prefix="camera_vo")
            self.slam = LidarSlam(config, link, gps_link(dataset, config.gps_ins.gps_sigma_m),
                                  None if camera is None else camera.motion)
            if resume:
                log.warning("%s: no checkpoint was written; mapping again from the first scan", run.path)
                run.rewind(0, 0)
                self.resumed.append({"from_scan": 0, "checkpoint": False})
        else:
            self.restore(saved)
        self.slam.read_keyframe_scans_back(run.keyframe_scan)  # the run directory stores them

    def restore(self, saved: bytes) -> None:
        try:
            self.slam, progress = checkpoint.loads(saved, self.run.keyframe_scan)
        except ValueError as exc:
            raise InputError(self.run.path / CHECKPOINT, str(exc)) from None
        if progress["version"] != __version__:
            raise InputError(self.run.path / CHECKPOINT, f"written by slam_app {progress['version']}, this is "
                                                         f"{__version__}: map again with --overwrite")
        if self.slam.config != self.config:
            raise InputError(self.run.path / "config.yaml", "differs from the configuration of the checkpoint")
        for name in ("scans_seen", "scan_indices", "register_ms", "keyframe_ms", "skipped", "deskewed_scans",
                     "other_records", "resumed", "imu_noise", "imu_disordered"):
            setattr(self, name, progress[name])
        self.camera = progress.get("camera")  # (a checkpoint from before the camera has none)
        self.timer.total_s.update(progress["stage_s"])
        self.started -= progress["wall_s"]
        self.run.rewind(len(self.slam.poses), len(self.slam.keyframes))
        self.resumed.append({"from_scan": self.scans_seen, "checkpoint": True})
        log.info("resuming from the checkpoint after %d scans (%d keyframes)", self.scans_seen,
                 len(self.slam.keyframes))

    def progress(self) -> dict:
        """The counters a resumed run needs beside the core's state."""
        return {"version": __version__, "scans_seen": self.scans_seen, "scan_indices": self.scan_indices,
                "register_ms": self.register_ms, "keyframe_ms": self.keyframe_ms, "skipped": self.skipped,
                "deskewed_scans": self.deskewed_scans,
                "other_records": self.other_records, "resumed": self.resumed, "imu_noise": self.imu_noise,
                "camera": self.camera,
                "imu_disordered": self.imu_disordered,
                "stage_s": dict(self.timer.total_s),
                "wall_s": time.perf_counter() - self.started}

    # the steps ----------------------------------------------------------------------------
    def execute(self) -> dict:
        self.write_ground_truth()
        self.stream()
        self.memory.stream_ended(len(self.slam.keyframes))
        self.check_bad_scans()
        self.write_odometry()
        result = self.optimise()
        self.write_graph(result)
        self.write_descriptors()
        self.memory.phase_ended("optimise")
        world_map = self.write_map(result)
        self.memory.phase_ended("map")
        metrics = self.metrics("complete")
        metrics["map_points"] = int(world_map.shape[0])
        metrics.update(self.evaluate(result))
        alignment = self.lidar_imu_alignment(result.odometry)
        if alignment is not None:
            metrics["lidar_imu_alignment"] = alignment
        placed = self.write_georeferenced(result.trajectory, result.T_gps_world)
        if placed is not None:
            metrics["georeference"] = placed
        return metrics

    def write_georeferenced(self, trajectory: Trajectory, T_gps_world: np.ndarray | None) -> dict | None:
        """``trajectory_enu_tum.txt``: the trajectory in the GPS frame (a recording with GPS), by
        the ``T_gps_world`` the final batch estimated with its GPS factors, else by the rigid
        transform that best fits the trajectory's antenna track to the fixes (the fixes then do
        not change the trajectory itself); with the fit's residuals either way."""
        link = gps_link(self.dataset, self.config.gps_ins.gps_sigma_m)
        if link is None:
            return None
        try:
            placed = georeference(trajectory, link.fixes, link.p_lidar_antenna, link.sigma_m)
        except ValueError as exc:
            log.warning("no georeferenced trajectory: %s", exc)
            return {"skipped": str(exc)}
        summary = {**placed.summary(), "T_gps_world_from": "rigid fit", "residuals_of": "the rigid fit"}
        if T_gps_world is not None:
            summary.update(T_gps_world=T_gps_world.tolist(), T_gps_world_from="the graph's GPS factors")
        self.run.write_trajectory(trajectory.transformed(np.array(summary["T_gps_world"])), prefix="trajectory_enu")
        log.info("georeferenced with %d GPS fixes (%d gated), residual rms %.3f m", placed.used.size,
                 placed.gated.size, summary["residual_rms_m"])
        return summary

    def lidar_imu_alignment(self, odometry: Trajectory) -> dict | None:
        """The lidar-IMU clock offset and rotation measured against the lidar odometry over the
        stretch the IMU covers without a gap (reported, not applied), for a recording with both
        (the samples the core holds: a bag streams them; from the rotation the core uses)."""
        link, T_lidar_imu = self.slam.imu, self.slam.T_lidar_imu()
        if link is None:
            return None
        if T_lidar_imu is None:
            return {"skipped": "the uncalibrated IMU's rotation was never estimated (the IMU chain did not start)"}
        try:
            found, span = align_over_gap_free_span(odometry, link.imu, np.linalg.inv(T_lidar_imu)[:3, :3])
        except ValueError as exc:
            return {"skipped": str(exc)}
        return {"clock_offset_s": found.offset_s, "R_imu_lidar": found.R_imu_lidar.tolist(),
                "rotation_change_deg": found.rotation_change_deg,
                "unobserved_axes_imu": found.unobserved_axes.tolist(), "poses": len(span),
                "gyro_residual_mrad": (1e3 * found.gyro.residual_rad).tolist(),
                "gyro_noise_density": found.gyro.gyro_noise_density,
                "span_s": [float(span.stamps[0]), float(span.stamps[-1])],
                "note": "imu.shifted(clock_offset_s) puts the IMU on the lidar clock; reported, not applied"}

    def write_ground_truth(self) -> None:
        """The reference in the lidar frame beside the run, first (a partial run has it too)."""
        if self.dataset.ground_truth is not None and self.dataset.ground_truth_frame == "lidar":
            self.run.write_trajectory(self.dataset.ground_truth, prefix="groundtruth")

    def stream(self) -> None:
        """Every record of the data set through the core, in time order (from the first scan not
        seen yet); bad scans skipped. With an IMU streamed beside the scans (a bag), each scan
        waits until the samples reach past its sweep (``IMU_WAIT_S`` more, the clock offset
        search), so that its deskewing and its keyframe's IMU factor have them."""
        remaining = None if self.max_frames is None else self.max_frames - self.scans_seen
        stream = self.dataset.stream(self.start + self.scans_seen, remaining) if remaining != 0 else iter(())
        link = self.slam.imu
        streamed = self.dataset.streams_imu and link is not None
        pending: deque[LidarScan | ScanError] = deque()
        # a resumed run's core holds the samples it had: the stream repeats those from its scan on
        last_imu = -np.inf if link is None or link.samples.newest is None else link.samples.newest
        resumed_until = last_imu
        with closing(timed_records(stream, self.timer)) as records:  # an error here stops the reader
            for item in records:
                if isinstance(item, (ScanError, LidarScan)):
                    pending.append(item)
                elif isinstance(item, ImuBatch) and streamed:
                    fresh = _increasing_after(item.stamps, last_imu)
                    if fresh.size < len(item):
                        self._drop_disordered(item.stamps, fresh, resumed_until)
                    if fresh.size:
                        self.slam.add_imu(ImuBatch(item.stamps[fresh], item.gyro[fresh], item.accel[fresh]))
                        last_imu = float(item.stamps[fresh[-1]])
                else:  # camera frames; IMU records with nothing to use them
                    self.other_records += 1
                    if isinstance(item, ImuBatch) and self.imu_unused is None and link is None:
                        self.imu_unused = ("IMU samples with no calibration to use them (T_imu_lidar, noise): "
                                           "mapped lidar-only; bind them in a recording manifest (slam-app datasets)")
                        log.warning("%s: %s", self.dataset.path, self.imu_unused)
                while pending and not (streamed and _waits_for_imu(pending, last_imu)):
                    self.take(pending.popleft())
            while pending:
                self.take(pending.popleft())

    def _drop_disordered(self, stamps: np.ndarray, kept: np.ndarray, resumed_until: float) -> None:
        """Count (and say once) the streamed IMU samples dropped for going back in time; those
        up to where a resumed run's samples reach are its stream repeating them, not disorder."""
        dropped = np.setdiff1d(np.arange(len(stamps)), kept)
        disordered = int(np.sum(stamps[dropped] > resumed_until))
        if disordered and not self.imu_disordered:
            log.warning("%s: IMU header stamps go back in time; %d sample(s) dropped (counted in metrics.json "
                        "frames.imu_samples_dropped)", self.dataset.path, disordered)
        self.imu_disordered += disordered

    def take(self, item: LidarScan | ScanError) -> None:
        """One scan (or a scan that could not be read) through the core, and the callbacks."""
        self.scans_seen += 1
        if isinstance(item, ScanError):
            self.skip(item)
        else:
            self.process(item)
        if self.on_scan is not None:
            self.on_scan(self.scans_seen)
        if self.on_update is not None:
            self.on_update(self.slam)

    def process(self, scan: LidarScan) -> None:
        t0 = time.perf_counter()
        try:
            registration = self.slam.register(scan)
        except ScanError as error:
            self.skip(error)
            return
        t1 = time.perf_counter()
        self.timer.add("register", t1 - t0)
        self.register_ms.append(1e3 * (t1 - t0))
        step = self.slam.commit(scan, registration)  # keyframe decision and pose graph
        t2 = time.perf_counter()
        self.timer.add("keyframe", t2 - t1)
        self.keyframe_ms.append(1e3 * (t2 - t1))
        self.deskewed_scans += int(step.deskewed)
        self.scan_indices.append(scan.index)
        self.run.append_pose(step.stamp, step.T_world_lidar)
        if step.first_keyframe_again is not None:
            self.run.replace_keyframe_scan(step.first_keyframe_again)
        if step.keyframe is not None:
            self.run.add_keyframe(step.keyframe)
            self.memory.keyframe_made(len(self.slam.keyframes))
        self.timer.add("write", time.perf_counter() - t2)
        if step.keyframe is not None:
            self.maybe_checkpoint()

    def maybe_checkpoint(self) -> None:
        """The state ``map --resume`` goes on from, after a keyframe: at most every
        ``run.checkpoint_interval_s`` and never more than ``CHECKPOINT_MAX_SHARE`` of the time
        (a checkpoint's cost grows with the run: the whole pose graph)."""
        interval = self.config.run.checkpoint_interval_s
        now = time.perf_counter()
        if interval is None or now - self.last_checkpoint < max(interval, self.checkpoint_s / CHECKPOINT_MAX_SHARE):
            return
        self.run.write_checkpoint(checkpoint.dumps(self.slam, self.progress()))
        self.last_checkpoint = time.perf_counter()
        self.checkpoint_s = self.last_checkpoint - now
        self.timer.add("checkpoint", self.checkpoint_s)

    def skip(self, error: ScanError) -> None:
        log.warning("skipping scan: %s", error.one_line())
        self.skipped.append({"source": str(error.path), "reason": error.message})

    def check_bad_scans(self) -> None:
        """The bad-scan policy: no usable scan, or more bad ones than ``run.max_bad_scan_fraction``."""
        seen, bad = self.scans_seen, len(self.skipped)
        if seen and not self.slam.poses:
            first = self.skipped[0]
            raise InputError(first["source"], f"{first['reason']} (no usable scan: {bad} of {seen} bad)")
        limit = self.config.run.max_bad_scan_fraction
        if seen and bad / seen > limit:
            first = self.skipped[0]
            raise InputError(first["source"], f"{first['reason']} ({bad} of {seen} scans unusable, more than "
                                              f"run.max_bad_scan_fraction = {limit})")

    def write_odometry(self) -> None:
        self.write_partial()
        self.run.write_trajectory(self.slam.trajectory(), prefix="trajectory_odometry")
        self.run.write_text("scan_timing.csv", "scan_index,stamp,register_ms,keyframe_ms\n" + "".join(
            f"{i},{s!r},{ms:.3f},{kf:.3f}\n"
            for i, s, ms, kf in zip(self.scan_indices, self.slam.stamps, self.register_ms, self.keyframe_ms)))

    def optimise(self) -> SlamResult:
        t0 = time.perf_counter()
        for edge in self.inject_edges:
            self.slam.add_loop_edge(edge)
        marks = [("start", t0)]  # (step, when it ended): the batch's steps, then "batch"

        def step_done(name: str) -> None:
            marks.append((name, time.perf_counter()))
            self.memory.phase_ended(name)

        result = self.slam.finish(step_done)
        end = time.perf_counter()
        # each step from the previous one's end (the first: the global guess included; a failed
        # attempt's time goes with the step after it)
        self.batch_steps_s = {name: at - before for (_, before), (name, at) in zip(marks, marks[1:])
                              if name != "batch"}
        batch_end = next((at for name, at in marks if name == "batch"), None)  # None without a pose graph
        self.timer.add("optimize", (batch_end or end) - t0)
        if batch_end is not None:
            self.timer.add("imu_edges", end - batch_end)  # the IMU factors as edges (no IMU chain: about 0)
        return result

    def write_graph(self, result: SlamResult) -> None:
        """graph.g2o (the lidar graph) and graph.json (also the IMU factors as kind ``imu``
        edges, the g2o file having no field to tell the kinds apart, and the GPS factors), the
        optimised trajectory and keyframe poses."""
        if result.graph is None:
            return
        t0 = time.perf_counter()
        graph = result.graph
        stamps = {k.id: k.stamp for k in self.slam.keyframes}
        self.run.write_text("graph.g2o", format_g2o(result.keyframe_poses, graph.edges))
        gps = None
        if result.gps_fixes:
            link = gps_link(self.dataset, self.config.gps_ins.gps_sigma_m)
            gps = gps_json(result.gps_fixes, result.T_gps_world, link.sigma_m)
        self.run.write_text("graph.json", to_json(graph_json(result.keyframe_poses, stamps,
                                                             graph.edges + result.imu_edges, graph.rejected, gps)))
        self.run.write_trajectory(result.trajectory)
        self.run.rewrite_keyframe_poses(result.keyframe_poses)
        self.timer.add("optimize", time.perf_counter() - t0)

    def write_descriptors(self) -> None:
        """The keyframes' place descriptors, which ``localize`` and ``merge`` reuse."""
        self.run.write_descriptors(self.slam.place_descriptors())

    def write_map(self, result: SlamResult) -> np.ndarray:
        t0 = time.perf_counter()
        keyframes = self.slam.keyframes
        world_map = build_map([result.keyframe_poses[k.id] for k in keyframes], self.slam.keyframe_scans(),
                              self.config.map.voxel_size)
        write_map_ply(self.run.path, world_map)
        self.timer.add("map", time.perf_counter() - t0)
        return world_map

    def evaluate(self, result: SlamResult) -> dict:
        """ATE / RPE against the data set's ground truth (same lidar frame, same clock)."""
        if self.dataset.ground_truth is None:
            return {}
        out = {"evaluation": self._evaluate(result.trajectory)}
        if result.graph is not None:
            out["evaluation_odometry"] = self._evaluate(result.odometry)
        return out

    # what the lifecycle needs -------------------------------------------------------------
    def write_partial(self) -> None:
        """Write what has been computed so far (trajectory, keyframe index)."""
        t0 = time.perf_counter()
        if self.slam.poses:
            self.run.write_trajectory(self.slam.trajectory())
        self.run.write_keyframe_index()
        self.timer.add("write", time.perf_counter() - t0)

    def metrics(self, status: str, error: str | None = None) -> dict:
        processed = len(self.slam.poses)
        wall = time.perf_counter() - self.started
        loop_time = sum(self.timer.total_s.get(k, 0.0) for k in ("load", "register", "keyframe", "write",
                                                              "checkpoint"))
        summary = self.slam.summary()
        data = {
            "status": status,
            "slam_app_version": __version__,
            "dataset": self.dataset.summary(),
            "sensor_profile": self.sensor_profile,
            "frames": {
                "scans_seen": self.scans_seen,
                "registered": processed,
                "skipped": len(self.skipped),
                "deskewed": self.deskewed_scans,
                "keyframes": len(self.slam.keyframes),
                "non_lidar_records_ignored": self.other_records,
                "imu_unused": self.imu_unused,
                "imu_samples_dropped": self.imu_disordered,
            },
            "skipped_scans": self.skipped,
            "resumed": self.resumed,
            "imu_noise": self.imu_noise,
            "camera": self.camera,
            "wall_time_s": wall,
            "odometry": summary["odometry"],
            "scans_per_s": processed / loop_time if loop_time > 0 else None,
            "stages": self.timer.as_ms(processed),
            "peak_rss_mb": peak_rss_mb(),
            "memory": self.memory.summary(),
            "final_batch_steps_s": self.batch_steps_s,
            "allocator": self.allocator,
            "keyframe_scans": {"in_ram": self.slam.scans.in_ram(), "read_back": self.slam.scans.reads},
        }
        for key in ("loops", "graph"):
            if key in summary:
                data[key] = summary[key]
        if error is not None:
            data["error"] = error
        return data

    def _evaluate(self, trajectory: Trajectory) -> dict:
        dataset = self.dataset
        if dataset.ground_truth_frame != "lidar":
            return {"skipped": f"ground truth is in the {dataset.ground_truth_frame} frame"}
        max_diff = 0.5 * self.config.dataset.nominal_period_s
        try:
            result = evaluate(trajectory, dataset.ground_truth, max_diff=max_diff)
        except ValueError as exc:
            log.warning("evaluation skipped: %s", exc)
            return {"skipped": str(exc)}
        result["reference"] = dataset.ground_truth_source or "dataset ground truth"
        result["max_time_diff_s"] = max_diff
        return result


def run_mapping(
    dataset: Dataset,
    config: SlamConfig,
    run: RunDirectory,
    start: int = 0,
    max_frames: int | None = None,
    on_scan: ProgressCallback | None = None,
    inject_edges: list[Edge] | None = None,
    on_update: Callable[[LidarSlam], None] | None = None,
    resume: bool = False,
    profiled: ProfiledConfig | None = None,
) -> dict:
    """Map the lidar scans of ``dataset`` into ``run``; returns metrics.json's content.

    The sensor profile of the first scans sets what ``config`` leaves unset (``profile_config``);
    ``profiled`` is that result when the caller has it already (its config is the one mapped).

    ``inject_edges`` are added to the pose graph before the final optimisation (for tests: a
    deliberately false loop). ``on_update(slam)`` runs after every scan (the live viewer).
    ``resume``: go on from ``run``'s checkpoint (``LidarMappingJob``). Failures follow ``run_lifecycle``.
    """
    if not dataset.has_lidar:
        raise InputError(dataset.path, dataset.no_lidar_reason())
    log.info("mapping %s with %s loader: %s", dataset.path, dataset.name, dataset.summary())
    if profiled is None:
        profiled = profile_config(dataset, config, start)
    config = profiled.config
    return run_lifecycle(lambda: LidarMappingJob(dataset, config, run, start, max_frames, on_scan, inject_edges,
                                                 on_update, resume, profiled.summary()), config, run,
                         resuming=resume)

