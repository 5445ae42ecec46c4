"""Feeds a data set's stream to the subsystems in time order and writes the run directory.

Owns no math: registration is in ``lidar/``, the map in ``mapping.py``, metrics in
``evaluation.py``, the on-disk layout in ``session.py``.
"""

from __future__ import annotations

import logging
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from slam_app import __version__
from slam_app.config import SlamConfig, dump_config
from slam_app.datasets.base import Dataset
from slam_app.errors import InputError, ScanError
from slam_app.evaluation import evaluate
from slam_app.graph.backend import KeyframeBackend
from slam_app.graph.imu_factors import LidarImu
from slam_app.graph.io import format_g2o, graph_json
from slam_app.graph.pose_graph import Edge
from slam_app.lidar.keyframes import KeyframeSelector
from slam_app.lidar.odometry import make_odometry
from slam_app.lidar.preprocess import voxel_downsample
from slam_app.mapping import build_map, write_cloud
from slam_app.session import RunDirectory, to_json
from slam_app.trajectory import Trajectory
from slam_app.types import Keyframe, LidarScan
from slam_app.vio.imu import integrate_rotation

log = logging.getLogger(__name__)

ProgressCallback = Callable[[int], None]


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


@dataclass
class _StageTimer:
    total_s: dict[str, float] = field(default_factory=dict)

    def add(self, stage: str, seconds: float) -> None:
        self.total_s[stage] = self.total_s.get(stage, 0.0) + seconds

    def as_ms(self, scans: int) -> dict:
        return {stage: {"total_ms": 1e3 * t, "per_scan_ms": 1e3 * t / max(scans, 1)}
                for stage, t in self.total_s.items()}


def lidar_imu_link(dataset: Dataset) -> LidarImu | None:
    """The recording's IMU with what lidar-inertial needs (noise, T_base_lidar), else None."""
    imu = getattr(dataset, "imu", None)
    calibration = dataset.calibration
    if imu is None or calibration.imu_noise is None or calibration.T_base_lidar is None:
        return None
    T_base_imu = calibration.T_base_imu if calibration.T_base_imu is not None else np.eye(4)
    return LidarImu(imu, calibration.imu_noise, np.linalg.inv(calibration.T_base_lidar) @ T_base_imu)


class LidarMapper:
    """State of one lidar mapping run: odometry, keyframes, partial outputs."""

    def __init__(self, dataset: Dataset, config: SlamConfig, run: RunDirectory) -> None:
        self.dataset = dataset
        self.config = config
        self.run = run
        self.odometry = make_odometry(config.lidar)
        self.selector = KeyframeSelector(config.keyframes.distance_m, config.keyframes.angle_deg)
        self.stamps: list[float] = []
        self.poses: list[np.ndarray] = []
        self.scan_indices: list[int] = []
        self.keyframes: list[Keyframe] = []
        self.keyframe_of_scan: list[int] = []
        self.register_ms: list[float] = []
        self.lidar_imu = lidar_imu_link(dataset) if (config.lidar.imu_factors or config.lidar.imu_prediction) else None
        self.backend = (KeyframeBackend(config.loop, config.lidar.effective_voxel_size(),
                                        self.lidar_imu if config.lidar.imu_factors else None,
                                        config.lidar.imu_odometry_cauchy, config.lidar.imu_odometry_effective_points)
                        if config.loop.optimize else None)
        self.skipped: list[dict] = []
        self.deskewed_scans = 0
        self.other_records = 0
        self.timer = _StageTimer()
        self.started = time.perf_counter()
        self.scans_seen = 0

    def trajectory(self) -> Trajectory:
        if not self.poses:
            return Trajectory(np.empty(0), np.empty((0, 4, 4)))
        return Trajectory(np.asarray(self.stamps), np.stack(self.poses))

    def _seed_rotation_from_imu(self, t0: float, t1: float) -> None:
        """KISS-ICP predicts with its last motion; replace its rotation by the gyro's (bias from
        the pose graph when it has one), which also drives its deskewing."""
        kiss = getattr(self.odometry, "kiss", None)
        link = self.lidar_imu
        if kiss is None or not hasattr(kiss, "last_delta") or link.imu.stamps[0] > t0 or link.imu.stamps[-1] < t1:
            return
        bias = None
        chain = self.backend.imu_chain if self.backend is not None else None
        if chain is not None and chain.params is not None and self.keyframes:
            bias = chain.latest_bias(len(self.keyframes) - 1).gyroscope()
        R_imu = integrate_rotation(link.imu, t0, t1, bias)
        R_li = link.T_lidar_imu[:3, :3]
        kiss.last_delta[:3, :3] = R_li @ R_imu @ R_li.T

    def _skip(self, error: ScanError) -> None:
        log.warning("skipping scan: %s", error.one_line())
        self.skipped.append({"source": str(error.path), "reason": error.message})

    def process(self, scan: LidarScan) -> None:
        if self.stamps and scan.stamp <= self.stamps[-1]:
            raise InputError(scan.source, f"scan stamp {scan.stamp!r} is not after the previous "
                                          f"scan's {self.stamps[-1]!r} (timestamps go backwards)")
        t0 = time.perf_counter()
        if self.lidar_imu is not None and self.config.lidar.imu_prediction and self.stamps:
            self._seed_rotation_from_imu(self.stamps[-1], scan.stamp)
        try:
            step = self.odometry.register(scan)
        except ScanError as error:
            self._skip(error)
            return
        t1 = time.perf_counter()
        self.timer.add("register", t1 - t0)
        self.register_ms.append(1e3 * (t1 - t0))
        self.deskewed_scans += int(step.deskewed)
        self.stamps.append(step.stamp)
        self.poses.append(step.T_world_lidar)
        self.scan_indices.append(scan.index)
        if self.selector.is_keyframe(step.T_world_lidar):
            voxel = self.config.keyframes.voxel_size
            if voxel is None and step.points_downsampled is not None:
                points = step.points_downsampled
            else:
                points = voxel_downsample(step.points, voxel or self.config.lidar.effective_voxel_size() / 2)
            points = points.astype(np.float32).astype(np.float64)  # as stored: map == rebuilt map
            keyframe = Keyframe(len(self.keyframes), scan.index, step.stamp, step.T_world_lidar, points)
            self.keyframes.append(keyframe)
            self.run.add_keyframe(keyframe)
            if self.backend is not None:
                t2 = time.perf_counter()
                self.backend.add_keyframe(keyframe)
                self.timer.add("backend", time.perf_counter() - t2)
        self.keyframe_of_scan.append(len(self.keyframes) - 1)
        self.timer.add("keyframe", time.perf_counter() - t1)

    def corrected_trajectory(self, optimized: dict[int, np.ndarray]) -> Trajectory:
        """Every scan pose moved with the correction of its keyframe:
        ``T_opt(kf) @ inv(T_odom(kf)) @ T_odom(scan)``."""
        odometry = self.trajectory()
        corrections = {k.id: optimized[k.id] @ np.linalg.inv(k.T_world_lidar) for k in self.keyframes}
        poses = np.stack([corrections[kf] @ T for kf, T in zip(self.keyframe_of_scan, odometry.poses)])
        return Trajectory(odometry.stamps, poses)

    def flush(self) -> None:
        """Write what has been computed so far (trajectory, keyframe index)."""
        t0 = time.perf_counter()
        if self.poses:
            self.run.write_trajectory(self.trajectory())
        self.run.write_keyframe_index()
        self.timer.add("write", time.perf_counter() - t0)

    def _odometry_summary(self) -> dict:
        summary = {"kind": self.config.lidar.odometry}
        loam = getattr(self.odometry, "loam", self.odometry)
        if hasattr(loam, "still_chosen"):
            summary["loam_still_start_chosen"] = loam.still_chosen
        return summary

    def metrics(self, status: str, error: str | None = None) -> dict:
        processed = len(self.poses)
        wall = time.perf_counter() - self.started
        loop_time = sum(self.timer.total_s.get(k, 0.0) for k in ("load", "register", "keyframe", "write"))
        # "keyframe" includes the back-end's per-keyframe work (also listed on its own as "backend")
        data = {
            "status": status,
            "slam_app_version": __version__,
            "dataset": self.dataset.summary(),
            "frames": {
                "scans_seen": self.scans_seen,
                "registered": processed,
                "skipped": len(self.skipped),
                "deskewed": self.deskewed_scans,
                "keyframes": len(self.keyframes),
                "non_lidar_records_ignored": self.other_records,
            },
            "skipped_scans": self.skipped,
            "wall_time_s": wall,
            "odometry": self._odometry_summary(),
            "scans_per_s": processed / loop_time if loop_time > 0 else None,
            "stages": self.timer.as_ms(processed),
            "peak_rss_mb": peak_rss_mb(),
        }
        if self.backend is not None:
            graph = self.backend.graph
            edges_by_kind: dict[str, int] = {}
            for edge in graph.edges:
                edges_by_kind[edge.kind] = edges_by_kind.get(edge.kind, 0) + 1
            data["loops"] = self.backend.stats.as_dict()
            data["graph"] = {"nodes": len(graph.nodes), "edges": edges_by_kind, "solver_failures": graph.failures}
            chain = self.backend.imu_chain
            if chain is not None:
                data["graph"]["imu_factors"] = chain.factors
                data["graph"]["imu_steps_without_imu"] = chain.skipped
        if error is not None:
            data["error"] = error
        return data


def _check_bad_scans(mapper: LidarMapper, config: SlamConfig) -> None:
    seen = mapper.scans_seen
    bad = len(mapper.skipped)
    if seen and len(mapper.poses) == 0:
        first = mapper.skipped[0]
        raise InputError(first["source"], f"{first['reason']} (no usable scan: {bad} of {seen} bad)")
    if seen and bad / seen > config.run.max_bad_scan_fraction:
        first = mapper.skipped[0]
        raise InputError(first["source"], f"{first['reason']} ({bad} of {seen} scans unusable, more than "
                                          f"run.max_bad_scan_fraction = {config.run.max_bad_scan_fraction})")


def run_mapping(
    dataset: Dataset,
    config: SlamConfig,
    run: RunDirectory,
    start: int = 0,
    max_frames: int | None = None,
    on_scan: ProgressCallback | None = None,
    inject_edges: list[Edge] | None = None,
    on_update: Callable[[LidarMapper], None] | None = None,
) -> dict:
    """Map the lidar scans of ``dataset`` into ``run``; returns metrics.json's content.

    On any exception (bad input, Ctrl-C, a bug) the partial outputs and a metrics.json
    with ``status`` failed / interrupted are written, the INCOMPLETE marker stays, and the
    exception propagates. ``inject_edges`` are added to the pose graph before the final
    optimisation (for tests: a deliberately false loop). ``on_update(mapper)`` runs after
    every scan (the live viewer).
    """
    if not dataset.has_lidar:
        raise InputError(dataset.path, dataset.no_lidar_reason())
    run.write_config(dump_config(config))
    mapper = LidarMapper(dataset, config, run)
    log.info("mapping %s with %s loader: %s", dataset.path, dataset.name, dataset.summary())
    try:
        stream = iter(dataset.stream(start, max_frames))
        last_flush = time.perf_counter()
        while True:
            t0 = time.perf_counter()
            item = next(stream, None)
            mapper.timer.add("load", time.perf_counter() - t0)
            if item is None:
                break
            if isinstance(item, ScanError):
                mapper.scans_seen += 1
                mapper._skip(item)
            elif isinstance(item, LidarScan):
                mapper.scans_seen += 1
                mapper.process(item)
            else:
                mapper.other_records += 1
                continue
            if on_scan is not None:
                on_scan(mapper.scans_seen)
            if on_update is not None:
                on_update(mapper)
            if time.perf_counter() - last_flush >= config.run.flush_interval_s:
                mapper.flush()
                last_flush = time.perf_counter()
        _check_bad_scans(mapper, config)
        mapper.flush()
        odometry = mapper.trajectory()
        run.write_trajectory(odometry, prefix="trajectory_odometry")
        run.write_text("scan_timing.csv", "scan_index,stamp,register_ms\n" + "".join(
            f"{i},{s!r},{ms:.3f}\n" for i, s, ms in zip(mapper.scan_indices, mapper.stamps, mapper.register_ms)))
        keyframe_poses = {k.id: k.T_world_lidar for k in mapper.keyframes}
        trajectory = odometry
        if mapper.backend is not None:
            t0 = time.perf_counter()
            for edge in inject_edges or []:
                mapper.backend.add_loop_edge(edge)
            keyframe_poses = mapper.backend.finish()
            trajectory = mapper.corrected_trajectory(keyframe_poses)
            graph = mapper.backend.graph
            stamps = {k.id: k.stamp for k in mapper.keyframes}
            run.write_text("graph.g2o", format_g2o(keyframe_poses, graph.edges))
            # graph.json also lists the IMU factors as kind "imu" edges (the g2o file keeps the
            # lidar graph only: it has no field to tell the kinds apart)
            chain = mapper.backend.imu_chain
            imu_edges = chain.export_edges() if chain is not None else []
            run.write_text("graph.json", to_json(graph_json(keyframe_poses, stamps, graph.edges + imu_edges,
                                                            graph.rejected)))
            run.write_trajectory(trajectory)
            run.rewrite_keyframe_poses(keyframe_poses)
            mapper.timer.add("optimize", time.perf_counter() - t0)
        t0 = time.perf_counter()
        world_map = build_map([keyframe_poses[k.id] for k in mapper.keyframes], [k.points for k in mapper.keyframes],
                              config.map.voxel_size)
        write_cloud(run.path / ".map.tmp.ply", world_map)
        (run.path / ".map.tmp.ply").replace(run.path / "map.ply")
        mapper.timer.add("map", time.perf_counter() - t0)
        metrics = mapper.metrics("complete")
        metrics["map_points"] = int(world_map.shape[0])
        if dataset.ground_truth is not None and dataset.ground_truth_frame == "lidar":
            run.write_trajectory(dataset.ground_truth, prefix="groundtruth")
        if dataset.ground_truth is not None:
            metrics.update(_evaluate(trajectory, dataset, config))
            if mapper.backend is not None:
                metrics["evaluation_odometry"] = _evaluate(odometry, dataset, config)["evaluation"]
        run.write_metrics(metrics)
        run.mark_complete()
        return metrics
    except BaseException as exc:
        status = "interrupted" if isinstance(exc, KeyboardInterrupt) else "failed"
        message = exc.one_line() if isinstance(exc, InputError) else f"{type(exc).__name__}: {exc}"
        try:
            mapper.flush()
            run.write_metrics(mapper.metrics(status, message))
        except Exception:  # never mask the original error
            log.exception("could not write partial outputs")
        raise


def _evaluate(trajectory: Trajectory, dataset: Dataset, config: SlamConfig) -> dict:
    """ATE / RPE against the data set's ground truth (same lidar frame, same clock)."""
    reference = dataset.ground_truth
    if dataset.ground_truth_frame != "lidar":
        return {"evaluation": {"skipped": f"ground truth is in the {dataset.ground_truth_frame} frame"}}
    max_diff = 0.5 * config.dataset.nominal_period_s
    try:
        result = evaluate(trajectory, reference, max_diff=max_diff)
    except ValueError as exc:
        log.warning("evaluation skipped: %s", exc)
        return {"evaluation": {"skipped": str(exc)}}
    result["reference"] = getattr(dataset, "ground_truth_source", "dataset ground truth")
    result["max_time_diff_s"] = max_diff
    return {"evaluation": result}
