"""`slam-app localize`: a recording tracked in the map of a saved run (``core/localizer.py``),
written to a run directory of its own.

Reads the map run (complete, of this run format, its keyframes, descriptors, path and config),
checks that the recording comes from the same kind of sensor, streams the scans through the
localiser and writes ``trajectory_tum.txt`` / ``_kitti.txt`` (every scan with a pose in the map's
frame, one line as each comes), ``localization.json`` (every scan's status, fitness and what
happened), ``metrics.json`` and, with ``extend``, the keyframes it added and ``map.ply`` (the
prior map and the new part). The map run is only read.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam_app import __version__
from slam_app.config import SlamConfig, load_config
from slam_app.core.localizer import LocalizationStep, Localizer, PriorMap, Status
from slam_app.datasets.base import Dataset
from slam_app.errors import InputError, ScanError
from slam_app.evaluation import evaluate
from slam_app.jsonio import to_json
from slam_app.lidar.field_of_view import FieldOfView, field_of_view, sensor_mismatch
from slam_app.loop.descriptors import scan_context, scan_context_params
from slam_app.mapping import build_map, write_map_ply
from slam_app.pipelines.lidar import StageTimer, timed_records
from slam_app.pipelines.lifecycle import run_lifecycle
from slam_app.pipelines.memory import peak_rss_mb
from slam_app.pointcloud import voxel_downsample
from slam_app.session import (
    DESCRIPTORS,
    INCOMPLETE,
    RUN_FORMAT,
    Run,
    RunDirectory,
    load_run,
    read_array,
    read_metrics,
    run_status,
)
from slam_app.trajectory import Trajectory, read_tum
from slam_app.types import LidarScan

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class MapRun:
    """A saved run read back for reuse: its map, the config that made it, its sensor's field of
    view, the run as read (trajectory, keyframe entries, metrics) and its keyframes' place
    descriptors as stored (the loop search's; ``prior`` has one per keyframe scan)."""

    path: Path
    prior: PriorMap
    config: SlamConfig
    field_of_view: FieldOfView
    run: Run
    descriptors: np.ndarray

    @property
    def stamps(self) -> np.ndarray:
        """Of its keyframes."""
        return np.array([entry["stamp"] for entry in self.run.keyframes], dtype=np.float64)


def read_map_run(path: str | Path) -> MapRun:
    """A complete lidar run of this run format, as a prior map; InputError (one line) otherwise."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(path, "not a directory (the map run: a `slam-app map` output)")
    metrics = read_metrics(path)
    if (path / INCOMPLETE).exists():
        raise InputError(path, f"the map run is {run_status(path, metrics)}, not complete: finish it first "
                               "(`slam-app map --resume`)")
    if not metrics:
        raise InputError(path, "not a slam_app run directory (no metrics.json)")
    version = metrics.get("run_format")
    if version != RUN_FORMAT:
        written = "no run format (written before runs recorded one)" if version is None else f"run format {version}"
        raise InputError(path / "metrics.json", f"{written}; this slam_app reads run format {RUN_FORMAT}: map the "
                                                "recording again")
    if metrics.get("pipeline") == "localize":
        raise InputError(path, f"a localisation run, not a map: use its map run {metrics.get('map_run')}")
    run = load_run(path)
    if not run.keyframes:
        raise InputError(path, "the run has no lidar keyframes (a camera run, or no scan registered): no map to use")
    config = load_config(path / "config.yaml")
    poses = np.stack([np.asarray(entry["T_world_lidar"], dtype=np.float64) for entry in run.keyframes])
    scans = [run.keyframe_points(entry) for entry in run.keyframes]
    params = scan_context_params(config.loop)
    stored = _read_descriptors(path / "keyframes" / DESCRIPTORS, len(scans), params)
    descriptors = stored
    if config.loop.submap_keyframes != 1:  # the run's describe several keyframes; a query is one scan
        descriptors = np.stack([scan_context(scan, params) for scan in scans])
    index_format = _index_format(path / "keyframes" / "index.json")
    if index_format != RUN_FORMAT:
        raise InputError(path / "keyframes" / "index.json", f"run format {index_format}, metrics.json says "
                                                            f"{RUN_FORMAT}: the run directory is mixed up")
    drives = [path / f"trajectory_session_{name}_tum.txt" for name in ("a", "b")]
    if metrics.get("pipeline") == "merge" and all(p.is_file() for p in drives):
        paths = [read_tum(p).poses[:, :3, 3] for p in drives]  # two drives: the union would leave B's out
    else:
        paths = [run.trajectory.poses[:, :3, 3]]
    prior = PriorMap(poses, scans, descriptors, paths)
    return MapRun(path, prior, config, field_of_view(np.vstack(scans[:5])), run, stored)


def _index_format(path: Path) -> object:
    try:
        return json.loads(path.read_text()).get("format")
    except (OSError, ValueError, AttributeError) as exc:
        raise InputError(path, f"unreadable keyframe index: {exc}".splitlines()[0]) from None


def _read_descriptors(path: Path, count: int, params) -> np.ndarray:
    descriptors = read_array(path, "missing: the run keeps no place descriptors of its keyframes", "descriptors")
    if descriptors.shape != (count, params.rings, params.sectors):
        raise InputError(path, f"shape {descriptors.shape}, the run's {count} keyframes need "
                               f"{(count, params.rings, params.sectors)}")
    return descriptors.astype(np.float64)


class LocalizationJob:
    """One localisation run; the steps of ``execute`` and what the lifecycle needs on failure."""

    def __init__(self, dataset: Dataset, map_run: MapRun, config: SlamConfig, run: RunDirectory,
                 initial_pose: np.ndarray | None, search: bool, extend: bool, start: int = 0,
                 max_frames: int | None = None, on_scan: Callable[[int], None] | None = None,
                 on_step: Callable[[LocalizationStep, LidarScan], None] | None = None) -> None:
        self.dataset = dataset
        self.map_run = map_run
        self.config = config
        self.run = run
        self.start = start
        self.max_frames = max_frames
        self.on_scan = on_scan
        self.on_step = on_step
        self.mode = "global" if search else ("initial pose" if initial_pose is not None else "identity guess")
        # the map's descriptors were made with its own Scan Context settings: the queries must match them
        self.localizer = Localizer(map_run.prior, config.localize, config.lidar, config.keyframes,
                                   scan_context_params(map_run.config.loop), initial_pose, search, extend)
        self.extend = extend
        self.steps: list[LocalizationStep] = []
        self.skipped: list[dict] = []
        self.scans_seen = 0
        self.timer = StageTimer()
        self.started = time.perf_counter()

    def execute(self) -> dict:
        self.stream()
        if not self.steps:
            first = self.skipped[0] if self.skipped else {"source": self.dataset.path, "reason": "no scans"}
            raise InputError(first["source"], f"{first['reason']} (no usable scan to localise)")
        self.write_partial()
        metrics = self.metrics("complete")
        if self.extend:
            metrics["map_points"] = self.write_map()
        metrics.update(self.evaluate())
        return metrics

    def stream(self) -> None:
        with closing(timed_records(self.dataset.stream(self.start, self.max_frames), self.timer)) as records:
            for item in records:
                if isinstance(item, ScanError):
                    self.scans_seen += 1
                    log.warning("skipping scan: %s", item.one_line())
                    self.skipped.append({"source": str(item.path), "reason": item.message})
                elif isinstance(item, LidarScan):
                    self.scans_seen += 1
                    self.process(item)
                else:
                    continue
                if self.on_scan is not None:
                    self.on_scan(self.scans_seen)

    def process(self, scan: LidarScan) -> None:
        if not self.steps:
            self.check_sensor(scan)
        t0 = time.perf_counter()
        try:
            step = self.localizer.process(scan)
        except ScanError as error:
            log.warning("skipping scan: %s", error.one_line())
            self.skipped.append({"source": str(error.path), "reason": error.message})
            return
        t1 = time.perf_counter()
        self.timer.add("localize", t1 - t0)
        self.steps.append(step)
        if step.event is not None:
            log.info("scan %d: %s", step.scan_index, step.event)
        if step.T_map_lidar is not None:
            self.run.append_pose(step.stamp, step.T_map_lidar)
        if step.keyframe is not None:
            self.run.add_keyframe(step.keyframe)
        self.timer.add("write", time.perf_counter() - t1)
        if self.on_step is not None:
            self.on_step(step, scan)

    def check_sensor(self, scan: LidarScan) -> None:
        """The first scan must come from the kind of sensor that recorded the map."""
        seen = field_of_view(voxel_downsample(scan.points, self.config.lidar.effective_voxel_size() / 2))
        why = sensor_mismatch(self.map_run.field_of_view, seen)
        if why is not None:
            raise InputError(scan.source or self.dataset.path, f"recorded with another kind of sensor than the map "
                                                               f"run {self.map_run.path}: {why}")

    # outputs ----------------------------------------------------------------------------------
    def trajectory(self) -> Trajectory:
        posed = [s for s in self.steps if s.T_map_lidar is not None]
        if not posed:
            return Trajectory(np.empty(0), np.empty((0, 4, 4)))
        return Trajectory(np.array([s.stamp for s in posed]), np.stack([s.T_map_lidar for s in posed]))

    def write_partial(self) -> None:
        self.run.write_trajectory(self.trajectory())
        self.run.write_keyframe_index()
        self.run.write_text("localization.json", to_json({
            "map_run": str(self.map_run.path.resolve()), "mode": self.mode, "extend": self.extend,
            "frame": "the map run's world frame",
            "scans": [{"scan_index": s.scan_index, "stamp": s.stamp, "status": s.status.value,
                       "fitness": s.fitness, "event": s.event, "has_pose": s.T_map_lidar is not None}
                      for s in self.steps]}))

    def write_map(self) -> int:
        """With ``extend``: the prior map and the part added to it, as map.ply."""
        prior = self.map_run.prior
        added = self.localizer.extension
        world_map = build_map([*prior.T_world_lidar, *(k.T_world_lidar for k in added)],
                              [*prior.scans, *(k.points for k in added)], self.config.map.voxel_size)
        write_map_ply(self.run.path, world_map)
        return int(world_map.shape[0])

    def metrics(self, status: str, error: str | None = None) -> dict:
        counts = {s.value: 0 for s in Status}
        for step in self.steps:
            counts[step.status.value] += 1
        first = next((i for i, s in enumerate(self.steps) if s.status == Status.localised), None)
        elapsed = sum(self.timer.total_s.values())
        data = {
            "status": status,
            "slam_app_version": __version__,
            "pipeline": "localize",
            "map_run": str(self.map_run.path.resolve()),
            "mode": self.mode,
            "extend": self.extend,
            "dataset": self.dataset.summary(),
            "frames": {"scans_seen": self.scans_seen, "registered": len(self.steps), "skipped": len(self.skipped),
                       "with_pose": sum(s.T_map_lidar is not None for s in self.steps),
                       "keyframes": len(self.localizer.extension)},
            "localization": {
                "status_counts": counts,
                "first_localised_scan": None if first is None else self.steps[first].scan_index,
                "scans_until_localised": None if first is None else first + 1,
                "events": [{"scan_index": s.scan_index, "event": s.event} for s in self.steps if s.event],
            },
            "skipped_scans": self.skipped,
            "wall_time_s": time.perf_counter() - self.started,
            "scans_per_s": len(self.steps) / elapsed if elapsed > 0 else None,
            "stages": self.timer.as_ms(len(self.steps)),
            "peak_rss_mb": peak_rss_mb(),
        }
        if error is not None:
            data["error"] = error
        return data

    def evaluate(self) -> dict:
        """ATE / RPE of the posed scans against the recording's ground truth (SE3-aligned: the
        ground truth is in its own frame, not the map's)."""
        dataset = self.dataset
        trajectory = self.trajectory()
        if dataset.ground_truth is None or dataset.ground_truth_frame != "lidar" or len(trajectory.stamps) < 2:
            return {}
        try:
            result = evaluate(trajectory, dataset.ground_truth, max_diff=0.5 * self.config.dataset.nominal_period_s)
        except ValueError as exc:
            return {"evaluation": {"skipped": str(exc)}}
        return {"evaluation": result}


def parse_initial_pose(text: str) -> np.ndarray:
    """``x,y,z,yaw`` (m, m, m, deg) as a 4x4 ``T_map_lidar``."""
    parts = text.split(",")
    try:
        x, y, z, yaw = (float(p) for p in parts)
    except ValueError:
        raise InputError(None, f"--initial-pose wants x,y,z,yaw (m, m, m, deg), got {text!r}") from None
    if not np.all(np.isfinite([x, y, z, yaw])):
        raise InputError(None, f"--initial-pose has a value that is not finite: {text!r}")
    T = np.eye(4)
    c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [x, y, z]
    return T


def run_localization(dataset: Dataset, map_run: MapRun, config: SlamConfig, run: RunDirectory,
                     initial_pose: np.ndarray | None = None, search: bool = False, extend: bool = False,
                     start: int = 0, max_frames: int | None = None, on_scan: Callable[[int], None] | None = None,
                     on_step: Callable[[LocalizationStep, LidarScan], None] | None = None) -> dict:
    """Localise ``dataset`` in ``map_run`` into ``run``; returns metrics.json's content."""
    if not dataset.has_lidar:
        raise InputError(dataset.path, dataset.no_lidar_reason())
    return run_lifecycle(lambda: LocalizationJob(dataset, map_run, config, run, initial_pose, search, extend, start,
                                                 max_frames, on_scan, on_step), config, run)
