"""KITTI odometry image folders: ``sequences/XX/image_0`` (left gray), optional ``image_1``
(right), ``calib.txt`` (P0, P1 of the rectified pair), optional ``times.txt`` (nominal 10 Hz
when absent, said in the log) and ``poses/XX.txt`` (cam0 ground truth)."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from functools import partial
from pathlib import Path

import numpy as np

from slam_app.config import DatasetConfig
from slam_app.datasets.base import Dataset, StreamItem, frame_range, natural_key, scan_stamps
from slam_app.datasets.kitti_calib import read_kitti_calib
from slam_app.errors import InputError
from slam_app.trajectory import read_trajectory
from slam_app.types import Calibration, CameraCalibration, CameraFrame

log = logging.getLogger(__name__)


def _sequence_dir(path: Path) -> Path | None:
    if (path / "image_0").is_dir():
        return path
    sequences = sorted(p for p in (path / "sequences").glob("*") if (p / "image_0").is_dir())
    return sequences[0] if len(sequences) == 1 else None


def read_gray(path: Path) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise InputError(path, "not a readable image")
    return image


class KittiImagesDataset(Dataset):
    name = "kitti_images"
    description = "KITTI odometry images: sequences/XX/image_0 [image_1], calib.txt, [times.txt], poses/XX.txt"

    @classmethod
    def accepts(cls, path: Path) -> bool:
        return path.is_dir() and ((path / "image_0").is_dir() or any((path / "sequences").glob("*/image_0")))

    def __init__(self, path: Path, config: DatasetConfig) -> None:
        super().__init__(path, config)
        seq_dir = _sequence_dir(self.path)
        if seq_dir is None:
            raise InputError(self.path, "several KITTI sequences with image_0: pass the sequence folder")
        self.sequence_dir = seq_dir
        self.left = sorted((seq_dir / "image_0").glob("*.png"), key=natural_key)
        if not self.left:
            raise InputError(seq_dir / "image_0", "no .png images")
        right_dir = seq_dir / "image_1"
        self.right = sorted(right_dir.glob("*.png"), key=natural_key) if right_dir.is_dir() else []
        if self.right and [p.name for p in self.right] != [p.name for p in self.left]:
            raise InputError(right_dir, f"{len(self.right)} right images do not pair with the "
                                        f"{len(self.left)} left ones by name")
        self.stamps, self.stamp_source = scan_stamps(seq_dir / "times.txt", len(self.left),
                                                     config.nominal_period_s, seq_dir)
        calib_path = seq_dir / "calib.txt"
        if not calib_path.is_file():
            raise InputError(calib_path, "missing: the camera intrinsics come from P0 (and P1 for stereo)")
        calib = read_kitti_calib(calib_path)
        if "P0" not in calib:
            raise InputError(calib_path, "no P0 line")
        P0 = calib["P0"]
        fx, fy, cx, cy = float(P0[0, 0]), float(P0[1, 1]), float(P0[0, 2]), float(P0[1, 2])
        first = read_gray(self.left[0])
        resolution = (int(first.shape[1]), int(first.shape[0]))
        cameras = {"cam0": CameraCalibration((fx, fy, cx, cy), "none", (), resolution, np.eye(4))}
        self.baseline: float | None = None
        if self.right:
            if "P1" not in calib:
                raise InputError(calib_path, "no P1 line for the right camera (image_1)")
            self.baseline = float(-calib["P1"][0, 3] / calib["P1"][0, 0])
            T_cam0_cam1 = np.eye(4)
            T_cam0_cam1[0, 3] = self.baseline
            cameras["cam1"] = CameraCalibration((fx, fy, cx, cy), "none", (), resolution, T_cam0_cam1)
        self.calibration = Calibration(cameras=cameras, source=str(calib_path))
        self.ground_truth_frame = "cam0"
        default_gt = seq_dir.parent.parent / "poses" / f"{seq_dir.name}.txt"
        gt_path = Path(config.gt_path) if config.gt_path else default_gt
        if gt_path.is_file():
            self.ground_truth = read_trajectory(gt_path, stamps=self.stamps)
            if len(self.ground_truth) != len(self.left):
                raise InputError(gt_path, f"{len(self.ground_truth)} poses for {len(self.left)} images")
            self.ground_truth_source = str(gt_path)

    def lidar_count(self) -> int:
        return 0

    def no_lidar_reason(self) -> str:
        return "camera-only recording"

    def camera_count(self) -> int:
        return len(self.left)

    def stream(self, start: int = 0, max_frames: int | None = None) -> Iterator[StreamItem]:
        for index in frame_range(len(self.left), start, max_frames):
            stamp = float(self.stamps[index])
            yield CameraFrame(stamp, "cam0", self.left[index], partial(read_gray, self.left[index]))
            if self.right:
                yield CameraFrame(stamp, "cam1", self.right[index], partial(read_gray, self.right[index]))

    def summary(self) -> dict:
        info = super().summary()
        info.update(sequence=str(self.sequence_dir), images=len(self.left), stereo=bool(self.right),
                    stamps=self.stamp_source)
        if self.ground_truth is not None:
            info["ground_truth"] = self.ground_truth_source
        return info
