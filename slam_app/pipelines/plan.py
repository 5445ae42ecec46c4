"""Which pipeline maps a recording: lidar when it has scans, else GPS-INS when it has an IMU and
GPS (a manifest), else the camera pipelines (stereo VO, mono VIO, mono VO) by what it has and the
config allows."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from slam_app.config import SlamConfig
from slam_app.core.slam import LidarSlam
from slam_app.datasets.base import Dataset, frame_range
from slam_app.errors import InputError
from slam_app.pipelines.gps_ins import can_run_gps_ins, run_gps_ins
from slam_app.pipelines.lidar import run_mapping
from slam_app.pipelines.profile import ProfiledConfig, profile_config
from slam_app.pipelines.visual import choose_mode, run_visual
from slam_app.session import RunDirectory


@dataclass(frozen=True)
class MappingPlan:
    """``pipeline``: lidar | gps_ins | stereo_vo | mono_vio | mono_vo; ``frames``: the scans
    (lidar), GPS fixes (gps_ins) or camera frames it will read; ``config``: what it maps with
    (for lidar: the sensor profile's settings where the given config leaves them unset,
    ``profiled``)."""

    pipeline: str
    frames: int
    config: SlamConfig
    profiled: ProfiledConfig | None = None

    @property
    def unit(self) -> str:
        return {"lidar": "scans", "gps_ins": "fixes"}.get(self.pipeline, "frames")


def plan_mapping(dataset: Dataset, config: SlamConfig, start: int = 0, max_frames: int | None = None) -> MappingPlan:
    """Choose the pipeline and, for lidar, measure the sensor profile from ``start``; raises
    InputError when none can map the recording."""
    if max_frames is not None and max_frames <= 0:
        raise InputError(None, f"--max-frames must be positive, got {max_frames}")
    if dataset.has_lidar:
        pipeline, total = "lidar", dataset.lidar_count()
    elif can_run_gps_ins(dataset):
        if start or max_frames is not None:
            raise InputError(None, "--start / --max-frames select scans or camera frames; GPS-INS takes the whole "
                                   "recording")
        return MappingPlan("gps_ins", len(dataset.gps), config)
    elif dataset.camera_count() > 0:
        pipeline, total = choose_mode(dataset, config), dataset.camera_count()
    else:
        raise InputError(dataset.path, dataset.no_lidar_reason())
    frames = len(frame_range(total, start, max_frames))  # the loaders' own range check
    if pipeline != "lidar":
        return MappingPlan(pipeline, frames, config)
    profiled = profile_config(dataset, config, start)
    return MappingPlan(pipeline, frames, profiled.config, profiled)


def create_run(data: Path, out: Path, plan: MappingPlan, start: int = 0, max_frames: int | None = None,
               overwrite: bool = False) -> RunDirectory:
    """A fresh run directory for mapping ``data`` (never one holding the recording or its ground
    truth), with the invocation ``map --resume`` reads back."""
    gt_path = plan.config.dataset.gt_path
    inputs = [data] + ([gt_path] if gt_path else [])
    run = RunDirectory.create(out, overwrite=overwrite, inputs=inputs)
    run.write_invocation({"data": str(Path(data).resolve()), "start": start, "max_frames": max_frames,
                          "pipeline": plan.pipeline})
    return run


def run_plan(plan: MappingPlan, dataset: Dataset, run: RunDirectory, start: int = 0,
             max_frames: int | None = None, on_progress: Callable[[int], None] | None = None,
             on_update: Callable[[LidarSlam], None] | None = None, resume: bool = False) -> dict:
    """Run the planned pipeline into ``run``; ``on_progress(n)`` after each scan / frame,
    ``on_update(slam)`` (lidar only) after each scan; ``resume``: go on from the run's
    checkpoint (lidar only: the camera pipelines keep no checkpoint)."""
    if plan.pipeline == "lidar":
        return run_mapping(dataset, plan.config, run, start, max_frames, on_scan=on_progress, on_update=on_update,
                           resume=resume, profiled=plan.profiled)
    if resume:
        raise InputError(run.path, f"a {plan.pipeline} run cannot be resumed (only lidar runs keep a checkpoint): "
                                   "map it again with --overwrite")
    if plan.pipeline == "gps_ins":
        return run_gps_ins(dataset, plan.config, run, on_state=on_progress)
    return run_visual(dataset, plan.config, run, start, max_frames, on_frame=on_progress)
