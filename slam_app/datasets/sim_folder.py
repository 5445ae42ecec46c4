"""The simulator's sequence folder (``slam_app.sim``): ``lidar/`` (scan folder with per-point
times and ``poses.txt``), ``mav0/imu0`` (EuRoC-style IMU, its clock 1 s ahead as ``sim.json``
says), ``cam/`` (stereo observations of the town's landmarks, the stereo tracks) and
``sim.json`` (``T_body_lidar``; the IMU is the body). Lidar + IMU + stereo on one clock."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from slam_app.config import DatasetConfig
from slam_app.datasets.base import Dataset, StreamItem
from slam_app.datasets.euroc import EurocDataset
from slam_app.datasets.scan_folder import ScanFolderDataset
from slam_app.datasets.tracks import StereoTrackStream, read_sim_stereo
from slam_app.errors import InputError
from slam_app.types import Calibration


class SimDataset(Dataset):
    name = "sim"
    description = "slam_app simulator sequence: lidar/ scans + mav0/imu0 IMU + cam/ stereo tracks + sim.json"

    @classmethod
    def accepts(cls, path: Path) -> bool:
        return path.is_dir() and (path / "sim.json").is_file() and (path / "lidar").is_dir()

    def __init__(self, path: Path, config: DatasetConfig) -> None:
        super().__init__(path, config)
        meta_path = self.path / "sim.json"
        try:
            meta = json.loads(meta_path.read_text())
            T_body_lidar = np.asarray(meta["T_body_lidar"], dtype=np.float64).reshape(4, 4)
            offset_s = float(meta["imu_time_offset_ns"]) * 1e-9
        except (OSError, ValueError, KeyError) as exc:
            raise InputError(meta_path, f"not a simulator sequence description: {exc}") from None
        self.lidar = ScanFolderDataset(self.path / "lidar", config)
        imu_source = EurocDataset(self.path, DatasetConfig())
        if imu_source.imu is None:
            raise InputError(self.path / "mav0" / "imu0", "no IMU samples")
        raw = imu_source.imu
        self.imu = raw.shifted(offset_s)
        self.calibration = Calibration(T_base_lidar=T_body_lidar, T_base_imu=np.eye(4),
                                       imu_noise=imu_source.calibration.imu_noise, source=str(meta_path))
        if (self.path / "cam").is_dir():
            recording, stamps, T_body_cam0, sigma_px = read_sim_stereo(self.path / "cam")
            self.stereo_tracks = StereoTrackStream(recording, stamps, T_body_cam0, sigma_px,
                                                   str(self.path / "cam" / "observations.csv"))
        self.ground_truth = self.lidar.ground_truth
        self.ground_truth_source = self.lidar.ground_truth_source

    def lidar_count(self) -> int:
        return self.lidar.lidar_count()

    def lidar_stamps(self) -> np.ndarray:
        return self.lidar.lidar_stamps()

    def stream(self, start: int = 0, max_frames: int | None = None) -> Iterator[StreamItem]:
        return self.lidar.stream(start, max_frames)

    def summary(self) -> dict:
        info = super().summary()
        info.update(imu_samples=len(self.imu), lidar=self.lidar.summary(),
                    camera_frames=0 if self.stereo_tracks is None else len(self.stereo_tracks.recording.frames))
        return info
