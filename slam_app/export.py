"""Export a run directory to the formats other tools read."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import yaml

from slam_app.choices import ExportFormat
from slam_app.errors import InputError
from slam_app.mapping import build_map, write_cloud
from slam_app.session import load_run
from slam_app.trajectory import format_kitti, format_tum

FORMATS = tuple(f.value for f in ExportFormat)


def _check_output(out: Path, run_path: Path) -> None:
    """Refuse a folder, a missing parent folder, or one of the run's own files."""
    if out.is_dir():
        raise InputError(out, "is a folder: --out takes a file name")
    if not out.parent.is_dir():
        raise InputError(out, f"the folder {out.parent} does not exist")
    resolved = out.resolve()
    if resolved.parent == run_path.resolve() and resolved.exists() and not resolved.name.startswith("export_"):
        raise InputError(out, "is one of the run's own files: export to a new name (the default is export_<format>)")
    if run_path.resolve() / "keyframes" in resolved.parents:
        raise InputError(out, "is inside the run's keyframes folder: export elsewhere")


def export_run(run_path: str | Path, fmt: str, out: str | Path | None = None, odometry: bool = False,
               voxel_size: float | None = None) -> Path:
    """Write ``fmt`` of the run to ``out`` (default ``RUN/export.<ext>``); returns the path.
    Trajectories and maps use the optimised poses unless ``odometry``."""
    if fmt not in FORMATS:
        raise InputError(None, f"unknown format {fmt!r} (formats: {', '.join(FORMATS)})")
    if voxel_size is not None and not voxel_size > 0:
        raise InputError(None, f"--voxel must be positive, got {voxel_size:g}")
    run = load_run(run_path)
    ext = {"tum": "txt", "kitti": "txt"}.get(fmt, fmt)
    out = Path(out) if out is not None else run.path / f"export_{fmt}{'_odometry' if odometry else ''}.{ext}"
    _check_output(out, run.path)
    if fmt == "g2o":
        source = run.path / "graph.g2o"
        if not source.is_file():
            raise InputError(source, "run has no pose graph (was graph.enabled off?)")
        if source.resolve() != out.resolve():
            shutil.copyfile(source, out)
        return out
    if fmt in ("tum", "kitti"):
        trajectory = run.trajectory
        if odometry:
            from slam_app.trajectory import read_tum

            path = run.path / "trajectory_odometry_tum.txt"
            if not path.is_file():
                raise InputError(path, "run has no odometry trajectory")
            trajectory = read_tum(path)
        out.write_text(format_tum(trajectory) if fmt == "tum" else format_kitti(trajectory))
        return out
    if not run.keyframes:
        raise InputError(run.path / "keyframes", "run has no keyframes to build a map from")
    if voxel_size is None:
        config = yaml.safe_load((run.path / "config.yaml").read_text()) if (run.path / "config.yaml").is_file() else {}
        voxel_size = float(config.get("map", {}).get("voxel_size", 0.2))
    key = "T_world_lidar_odometry" if odometry else "T_world_lidar"
    poses = [np.array(k.get(key, k["T_world_lidar"])) for k in run.keyframes]
    scans = [run.keyframe_points(k) for k in run.keyframes]
    write_cloud(out, build_map(poses, scans, voxel_size))
    return out
