"""Recordings derived from real ones at run time (for tests and benches; never committed): a
subset of a scan folder's scans, each with a seeded share of its points dropped, written as a
scan folder of KITTI ``.bin`` files with the matching lines of its ``times.txt`` and
``poses.txt`` (and its ``calib.txt``)."""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from slam_app.config import DatasetConfig
from slam_app.datasets.pointcloud_io import read_cloud
from slam_app.datasets.scan_folder import ScanFolderDataset
from slam_app.errors import InputError


def derive_scan_folder(source: str | Path, out: str | Path, indices: Sequence[int], drop_fraction: float = 0.0,
                       seed: int = 0, poses_file: str = "poses.txt") -> Path:
    """Scans ``indices`` of the scan folder ``source`` into ``out`` (renumbered from 0), each
    keeping a random ``1 - drop_fraction`` of its points (one seeded generator for all).
    ``poses_file``: the reference in ``source`` (KITTI lines, one per scan) to carry over as
    ``poses.txt``."""
    source, out = Path(source), Path(out)
    dataset = ScanFolderDataset(source, DatasetConfig())
    if not 0.0 <= drop_fraction < 1.0:
        raise ValueError(f"drop_fraction must be in [0, 1), got {drop_fraction}")
    (out / "scans").mkdir(parents=True, exist_ok=False)
    rng = np.random.default_rng(seed)
    for new, index in enumerate(indices):
        raw = read_cloud(dataset.files[index])
        keep = rng.random(len(raw.points)) >= drop_fraction
        intensity = raw.intensity if raw.intensity is not None else np.zeros(len(raw.points))
        data = np.column_stack([raw.points[keep], intensity[keep]]).astype(np.float32)
        data.tofile(out / "scans" / f"{new:06d}.bin")
    (out / "times.txt").write_text("".join(f"{float(dataset.stamps[i])!r}\n" for i in indices))
    poses = source / poses_file
    if poses.is_file():
        lines = poses.read_text().splitlines()
        if len(lines) != len(dataset.files):
            raise InputError(poses, f"{len(lines)} poses for {len(dataset.files)} scans")
        (out / "poses.txt").write_text("".join(lines[i] + "\n" for i in indices))
    if (source / "calib.txt").is_file():
        shutil.copy(source / "calib.txt", out / "calib.txt")
    return out
