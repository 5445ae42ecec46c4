"""The interface every loader implements."""

from __future__ import annotations

import logging
import re
from abc import ABC, abstractmethod
from collections.abc import Iterator
from pathlib import Path
from typing import ClassVar, Union

import numpy as np

from slam_app.config import DatasetConfig
from slam_app.datasets.tracks import StereoTrackStream
from slam_app.errors import InputError, ScanError
from slam_app.trajectory import Trajectory
from slam_app.types import Calibration, CameraFrame, GpsFixes, ImuBatch, LidarScan

log = logging.getLogger(__name__)

StreamItem = Union[LidarScan, ImuBatch, CameraFrame, ScanError]


class Dataset(ABC):
    """A recording: a time-ordered stream of sensor records, and what else it declares.

    Every optional stream and fact is declared here and is None when the recording lacks it:
    ``imu`` (all IMU samples, on the recording's clock), ``gps`` (GPS fixes; the manifest loader),
    ``calibration`` (extrinsics, intrinsics, IMU noise), ``ground_truth`` (``T_world_lidar`` for
    lidar data sets, ``T_world_base`` (base = IMU) or ``T_world_cam0`` for camera ones;
    ``ground_truth_frame`` says which) and ``ground_truth_source`` (where it came from);
    ``nominal_stamps`` is True when the scan stamps are frame index x a nominal period;
    ``streams_imu`` is True when IMU samples come through :meth:`stream` instead (a bag);
    ``stereo_tracks`` a stereo camera as recorded tracks (the manifest's camera stream).
    A scan that cannot be read comes out of :meth:`stream` as a ScanError record, so that
    the caller decides whether to skip it.
    """

    name: ClassVar[str]
    description: ClassVar[str]

    def __init__(self, path: Path, config: DatasetConfig) -> None:
        self.path = Path(path)
        self.config = config
        self.imu: ImuBatch | None = None
        self.gps: GpsFixes | None = None
        self.calibration: Calibration | None = None
        self.ground_truth: Trajectory | None = None
        self.ground_truth_frame = "lidar"
        self.ground_truth_source: str | None = None
        self.nominal_stamps = False
        self.streams_imu = False
        self.stereo_tracks: StereoTrackStream | None = None

    @classmethod
    @abstractmethod
    def accepts(cls, path: Path) -> bool:
        """True when ``path`` looks like this kind of recording."""

    @property
    def has_lidar(self) -> bool:
        return self.lidar_count() > 0

    @abstractmethod
    def lidar_count(self) -> int:
        """Number of lidar scans in the recording (0 when there is no lidar)."""

    @abstractmethod
    def stream(self, start: int = 0, max_frames: int | None = None) -> Iterator[StreamItem]:
        """Records in time order; ``start`` / ``max_frames`` select lidar scans (or camera
        frames when there is no lidar)."""

    def camera_count(self) -> int:
        """Number of cam0 images (0 when there is no camera)."""
        return 0

    def lidar_stamps(self) -> np.ndarray | None:
        """Every scan's stamp without reading the scans, where the loader knows them (None:
        a bag's, known only as its messages are read)."""
        return None

    def no_lidar_reason(self) -> str:
        """Why ``slam-app map`` cannot run on this recording (when it has no lidar)."""
        return f"no lidar scans ({self.name} loader); camera / IMU pipelines are not available yet"

    def summary(self) -> dict:
        return {"loader": self.name, "path": str(self.path), "lidar_scans": self.lidar_count()}


def natural_key(path: Path) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def frame_range(total: int, start: int, max_frames: int | None) -> range:
    if start < 0:
        raise InputError(None, f"--start must be >= 0, got {start}")
    if total and start >= total:
        raise InputError(None, f"--start {start} is past the last of {total} frames")
    stop = total if max_frames is None else min(total, start + max_frames)
    return range(start, stop)


def check_increasing(stamps: np.ndarray, path: Path, what: str = "timestamps") -> None:
    """Raise InputError naming the first place where ``stamps`` do not increase."""
    if stamps.size < 2:
        return
    steps = np.diff(stamps)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = int(bad[0])
        raise InputError(
            path, f"{what} go backwards or repeat at entry {i + 1}: {float(stamps[i])!r} then {float(stamps[i + 1])!r}"
        )


NOMINAL_STAMPS = "nominal"


def scan_stamps(times_path: Path | None, count: int, nominal_period_s: float, where: Path) -> tuple[np.ndarray, str]:
    """Scan stamps from a times.txt, else frame index x the nominal period (logged); returns the
    stamps and where they came from."""
    if times_path is not None and times_path.is_file():
        return read_times_file(times_path, count), str(times_path)
    log.warning("%s: no times.txt; scan stamps are frame index x %.3f s", where, nominal_period_s)
    return (np.arange(count, dtype=np.float64) * nominal_period_s,
            f"{NOMINAL_STAMPS}: frame index x {nominal_period_s} s (no times.txt)")


def read_stamp_list(path: Path) -> np.ndarray:
    """One stamp per line (s; the first column where there are more), finite."""
    try:
        stamps = np.loadtxt(path, dtype=np.float64, ndmin=1, comments="#")
    except ValueError as exc:
        raise InputError(path, f"not a list of numbers: {exc}".splitlines()[0]) from None
    if stamps.ndim != 1:
        stamps = stamps[:, 0]
    if not np.isfinite(stamps).all():
        raise InputError(path, "contains NaN or inf")
    return stamps


def read_times_file(path: Path, expected: int) -> np.ndarray:
    """One stamp per line (s); must match the number of scans and increase."""
    stamps = read_stamp_list(path)
    if stamps.shape[0] != expected:
        raise InputError(path, f"{stamps.shape[0]} stamps for {expected} scans")
    check_increasing(stamps, path)
    return stamps
