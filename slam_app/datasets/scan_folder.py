"""A folder of scan files (``.bin``, ``.pcd``, ``.ply``, ``.las``, ``.laz``), directly or
under ``scans/``, with optional ``times.txt``, ``poses.txt`` and KITTI ``calib.txt``."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from slam_app.config import DatasetConfig
from slam_app.datasets.base import NOMINAL_STAMPS, Dataset, StreamItem, frame_range, natural_key, scan_stamps
from slam_app.datasets.kitti_calib import load_ground_truth
from slam_app.datasets.pointcloud_io import SCAN_SUFFIXES, read_cloud
from slam_app.datasets.scan_checks import make_scan
from slam_app.errors import InputError, ScanError

log = logging.getLogger(__name__)


def _supported_files(folder: Path) -> list[Path]:
    try:
        return [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES]
    except OSError as exc:
        raise InputError(folder, f"cannot list the folder: {exc.strerror}") from None


def scan_files(folder: Path) -> tuple[list[Path], dict[str, int]]:
    """Scan files of the most common supported suffix in ``folder``, naturally sorted, and the
    other supported suffixes it holds (suffix -> count), from one listing."""
    files = _supported_files(folder)
    if not files:
        return [], {}
    counts = Counter(p.suffix.lower() for p in files)
    suffix, _ = counts.most_common(1)[0]
    used = sorted((p for p in files if p.suffix.lower() == suffix), key=natural_key)
    return used, {other: n for other, n in counts.items() if other != suffix}


def _scan_dir(path: Path) -> Path | None:
    for candidate in (path, path / "scans"):
        if candidate.is_dir() and _supported_files(candidate):
            return candidate
    return None


class ScanFolderDataset(Dataset):
    name = "scans"
    description = "folder of .bin/.pcd/.ply/.las/.laz scans (or its scans/ subfolder) + times.txt, poses.txt"

    @classmethod
    def accepts(cls, path: Path) -> bool:
        return path.is_dir() and _scan_dir(path) is not None

    def __init__(self, path: Path, config: DatasetConfig) -> None:
        super().__init__(path, config)
        scan_dir = _scan_dir(self.path)
        if scan_dir is None:
            raise InputError(self.path, f"no scan files ({', '.join(SCAN_SUFFIXES)}) here or under scans/")
        self.scan_dir = scan_dir
        self.files, self.ignored = scan_files(scan_dir)
        if self.ignored:
            others = ", ".join(f"{n} {suffix}" for suffix, n in sorted(self.ignored.items()))
            log.warning("%s: mixes scan formats: mapping the %d %s files, ignoring %s (move them elsewhere to map "
                        "them)", scan_dir, len(self.files), self.files[0].suffix.lower(), others)
        times_path = next((p for p in (scan_dir / "times.txt", self.path / "times.txt") if p.is_file()), None)
        self.stamps, self.stamp_source = scan_stamps(times_path, len(self.files), config.nominal_period_s, self.path)
        self.nominal_stamps = self.stamp_source.startswith(NOMINAL_STAMPS)
        gt_path = Path(config.gt_path) if config.gt_path else next(
            (p for p in (self.path / "poses.txt", scan_dir / "poses.txt") if p.is_file()), None)
        if gt_path is not None:
            calib = next((p for p in (gt_path.parent / "calib.txt", self.path / "calib.txt") if p.is_file()), None)
            self.ground_truth, note = load_ground_truth(gt_path, self.stamps, calib)
            self.ground_truth_source = f"{gt_path} ({note})"
            log.info("ground truth: %s", self.ground_truth_source)

    def lidar_count(self) -> int:
        return len(self.files)

    def lidar_stamps(self) -> np.ndarray:
        return self.stamps

    def stream(self, start: int = 0, max_frames: int | None = None) -> Iterator[StreamItem]:
        for index in frame_range(len(self.files), start, max_frames):
            path = self.files[index]
            try:
                raw = read_cloud(path)
                yield make_scan(raw, index, float(self.stamps[index]), str(path))
            except ScanError as error:
                yield error

    def summary(self) -> dict:
        info = super().summary()
        info.update(scan_dir=str(self.scan_dir), stamps=self.stamp_source)
        if self.ignored:
            info["ignored_files"] = self.ignored
        if self.ground_truth is not None:
            info["ground_truth"] = self.ground_truth_source
        return info
