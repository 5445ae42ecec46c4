"""Recordings derived from real ones at run time (for tests and benches; never committed): a
subset of a scan folder's scans, each with a seeded share of its points dropped, or some of its
rings, or a forward view cut out (pseudo-sensors: a 32- or 16-beam lidar from a 64-beam one, a
solid-state view from a spinning one), written as a scan folder of KITTI ``.bin`` files with the
matching lines of its ``times.txt`` and ``poses.txt`` (and its ``calib.txt``)."""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from slam_app.config import DatasetConfig
from slam_app.datasets.pointcloud_io import read_cloud
from slam_app.datasets.ring_order import point_order_rings
from slam_app.datasets.scan_folder import ScanFolderDataset
from slam_app.errors import InputError


def _ring_mask(points: np.ndarray, ring_step: int, where: Path) -> np.ndarray:
    found = point_order_rings(points)
    if found is None:
        raise InputError(where, "no rings in the point order: cannot keep every n-th ring")
    keep = np.zeros(len(points), bool)
    for ring in found[0][::ring_step]:
        keep[ring] = True
    return keep


def derive_scan_folder(source: str | Path, out: str | Path, indices: Sequence[int], drop_fraction: float = 0.0,
                       seed: int = 0, poses_file: str = "poses.txt", ring_step: int = 1,
                       forward_fov_deg: float | None = None) -> Path:
    """Scans ``indices`` of the scan folder ``source`` into ``out`` (renumbered from 0), each
    keeping a random ``1 - drop_fraction`` of its points (one seeded generator for all), every
    ``ring_step``-th ring of its point order (``datasets/ring_order.py``), and with
    ``forward_fov_deg`` only the points within half that azimuth of the lidar's +x, in their file
    order. ``poses_file``: the reference in ``source`` (KITTI lines, one per scan) to carry over as
    ``poses.txt``."""
    source, out = Path(source), Path(out)
    dataset = ScanFolderDataset(source, DatasetConfig())
    if not 0.0 <= drop_fraction < 1.0:
        raise ValueError(f"drop_fraction must be in [0, 1), got {drop_fraction}")
    if ring_step < 1:
        raise ValueError(f"ring_step must be at least 1, got {ring_step}")
    (out / "scans").mkdir(parents=True, exist_ok=False)
    rng = np.random.default_rng(seed)
    for new, index in enumerate(indices):
        raw = read_cloud(dataset.files[index])
        keep = rng.random(len(raw.points)) >= drop_fraction
        if ring_step > 1:
            keep &= _ring_mask(raw.points, ring_step, dataset.files[index])
        if forward_fov_deg is not None:
            azimuth = np.degrees(np.arctan2(raw.points[:, 1], raw.points[:, 0]))
            keep &= np.abs(azimuth) <= forward_fov_deg / 2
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
