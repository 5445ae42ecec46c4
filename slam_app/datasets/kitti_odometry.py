"""KITTI odometry layout: ``sequences/XX/velodyne/*.bin``, ``calib.txt``, ``times.txt`` and
``poses/XX.txt`` (camera-frame GT, moved to the lidar frame with ``Tr``)."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from slam_app.config import DatasetConfig
from slam_app.datasets.base import NOMINAL_STAMPS, Dataset, StreamItem, frame_range, natural_key, scan_stamps
from slam_app.datasets.kitti_calib import load_ground_truth
from slam_app.datasets.pointcloud_io import read_bin
from slam_app.datasets.scan_checks import make_scan
from slam_app.errors import InputError, ScanError

log = logging.getLogger(__name__)


def _sequence_dir(path: Path) -> Path | None:
    if (path / "velodyne").is_dir():
        return path
    sequences = sorted(p for p in (path / "sequences").glob("*") if (p / "velodyne").is_dir())
    if len(sequences) == 1:
        return sequences[0]
    return None


class KittiOdometryDataset(Dataset):
    name = "kitti"
    description = "KITTI odometry: sequences/XX/velodyne/*.bin, calib.txt, times.txt, poses/XX.txt"

    @classmethod
    def accepts(cls, path: Path) -> bool:
        return path.is_dir() and ((path / "velodyne").is_dir() or any((path / "sequences").glob("*/velodyne")))

    def __init__(self, path: Path, config: DatasetConfig) -> None:
        super().__init__(path, config)
        seq_dir = _sequence_dir(self.path)
        if seq_dir is None:
            found = sorted(p.parent.name for p in (self.path / "sequences").glob("*/velodyne") if p.is_dir())
            if not found:
                raise InputError(self.path, "no KITTI sequence here (expected velodyne/ or sequences/XX/velodyne/)")
            raise InputError(self.path, f"several KITTI sequences ({', '.join(found)}): "
                                        f"pass the sequence folder, e.g. sequences/{found[0]}")
        self.sequence_dir = seq_dir
        self.sequence_id = seq_dir.name
        self.files = sorted((seq_dir / "velodyne").glob("*.bin"), key=natural_key)
        if not self.files:
            raise InputError(seq_dir / "velodyne", "no .bin scans")
        self.stamps, self.stamp_source = scan_stamps(seq_dir / "times.txt", len(self.files),
                                                     config.nominal_period_s, seq_dir)
        self.nominal_stamps = self.stamp_source.startswith(NOMINAL_STAMPS)
        calib_path = seq_dir / "calib.txt"
        default_gt = seq_dir.parent.parent / "poses" / f"{self.sequence_id}.txt"
        gt_path = Path(config.gt_path) if config.gt_path else default_gt
        if gt_path.is_file():
            if not calib_path.is_file() and not config.gt_path:
                raise InputError(calib_path, "missing: needed to move the camera-frame poses to the lidar frame")
            self.ground_truth, note = load_ground_truth(gt_path, self.stamps, calib_path)
            self.ground_truth_source = f"{gt_path} ({note})"

    def lidar_count(self) -> int:
        return len(self.files)

    def lidar_stamps(self) -> np.ndarray:
        return self.stamps

    def stream(self, start: int = 0, max_frames: int | None = None) -> Iterator[StreamItem]:
        for index in frame_range(len(self.files), start, max_frames):
            path = self.files[index]
            try:
                yield make_scan(read_bin(path), index, float(self.stamps[index]), str(path))
            except ScanError as error:
                yield error

    def summary(self) -> dict:
        info = super().summary()
        info.update(sequence=str(self.sequence_dir), stamps=self.stamp_source)
        if self.ground_truth is not None:
            info["ground_truth"] = self.ground_truth_source
        return info
