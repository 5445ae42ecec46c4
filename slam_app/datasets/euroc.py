"""EuRoC ASL folder: ``mav0/cam0``, ``mav0/cam1``, ``mav0/imu0`` with their ``sensor.yaml``
and ``mav0/state_groundtruth_estimate0`` (GT of the body = IMU frame in the Vicon world)."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from functools import partial
from pathlib import Path

import numpy as np
import yaml

from slam_app.config import DatasetConfig
from slam_app.datasets.base import Dataset, StreamItem, check_increasing, frame_range
from slam_app.errors import InputError
from slam_app.trajectory import Trajectory
from slam_app.types import Calibration, CameraCalibration, CameraFrame, ImuBatch, ImuNoise

log = logging.getLogger(__name__)

NS = 1e-9


def read_sensor_yaml(path: Path) -> dict:
    """EuRoC sensor.yaml (OpenCV-style ``%YAML:1.0`` header tolerated)."""
    if not path.is_file():
        raise InputError(path, "calibration file missing")
    text = path.read_text()
    if text.startswith("%YAML"):
        text = text.split("\n", 1)[1] if "\n" in text else ""
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise InputError(path, f"not valid YAML: {str(exc).splitlines()[0]}") from None
    return data


def _matrix(entry: dict, path: Path, key: str) -> np.ndarray:
    try:
        return np.asarray(entry["data"], dtype=np.float64).reshape(int(entry["rows"]), int(entry["cols"]))
    except (KeyError, TypeError, ValueError):
        raise InputError(path, f"{key} is not a rows/cols/data matrix") from None


def read_csv_rows(path: Path, min_columns: int) -> np.ndarray:
    if not path.is_file():
        raise InputError(path, "file missing")
    try:
        data = np.loadtxt(path, delimiter=",", comments="#", dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise InputError(path, f"bad CSV row: {exc}".splitlines()[0]) from None
    if data.shape[0] == 0 or data.shape[1] < min_columns:
        raise InputError(path, f"expected rows of at least {min_columns} columns")
    return data


def read_imu_csv(path: Path, time_offset_s: float = 0.0) -> ImuBatch:
    """EuRoC ``imu0/data.csv``: ``timestamp [ns], w_x, w_y, w_z [rad/s], a_x, a_y, a_z [m/s^2]``,
    stamped ``t - time_offset_s`` (s)."""
    data = read_csv_rows(path, 7)
    check_increasing(data[:, 0], path, "IMU timestamps")
    return ImuBatch(stamps=data[:, 0] * NS - time_offset_s, gyro=data[:, 1:4].copy(), accel=data[:, 4:7].copy())


def _read_stamps_ns(path: Path) -> tuple[np.ndarray, list[str]]:
    """cam data.csv: ``timestamp [ns],filename`` -> int64 ns and file names."""
    if not path.is_file():
        raise InputError(path, "file missing")
    stamps, names = [], []
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) < 2 or not parts[0].isdigit():
            raise InputError(path, f"line {line_no}: expected 'timestamp_ns,filename'")
        stamps.append(int(parts[0]))
        names.append(parts[1])
    return np.asarray(stamps, dtype=np.int64), names


class EurocDataset(Dataset):
    name = "euroc"
    description = "EuRoC ASL folder: mav0/cam0, cam1, imu0 (+ sensor.yaml), state_groundtruth_estimate0"

    @classmethod
    def accepts(cls, path: Path) -> bool:
        root = path / "mav0" if (path / "mav0").is_dir() else path
        return root.is_dir() and ((root / "imu0").is_dir() or (root / "cam0").is_dir())

    def __init__(self, path: Path, config: DatasetConfig) -> None:
        super().__init__(path, config)
        self.root = self.path / "mav0" if (self.path / "mav0").is_dir() else self.path
        self.ground_truth_frame = "base"
        self.cameras: dict[str, tuple[np.ndarray, list[Path]]] = {}
        cameras: dict[str, CameraCalibration] = {}
        for cam_id in ("cam0", "cam1"):
            cam_dir = self.root / cam_id
            if not cam_dir.is_dir():
                continue
            stamps_ns, names = _read_stamps_ns(cam_dir / "data.csv")
            check_increasing(stamps_ns.astype(np.float64), cam_dir / "data.csv", "image timestamps")
            files = [cam_dir / "data" / n for n in names]
            missing = next((f for f in files if not f.is_file()), None)
            if missing is not None:
                raise InputError(missing, f"image listed in {cam_dir / 'data.csv'} is missing")
            self.cameras[cam_id] = (stamps_ns, files)
            cameras[cam_id] = self._camera_calibration(cam_dir / "sensor.yaml")
        imu_noise = None
        T_base_imu = None
        imu_dir = self.root / "imu0"
        if imu_dir.is_dir():
            imu_yaml = imu_dir / "sensor.yaml"
            info = read_sensor_yaml(imu_yaml)
            T_base_imu = _matrix(info.get("T_BS", {}), imu_yaml, "T_BS")
            try:
                imu_noise = ImuNoise(
                    gyro_noise_density=float(info["gyroscope_noise_density"]),
                    gyro_random_walk=float(info["gyroscope_random_walk"]),
                    accel_noise_density=float(info["accelerometer_noise_density"]),
                    accel_random_walk=float(info["accelerometer_random_walk"]),
                    rate_hz=float(info["rate_hz"]) if "rate_hz" in info else None,
                )
            except KeyError as exc:
                raise InputError(imu_yaml, f"missing IMU noise parameter {exc.args[0]}") from None
            self.imu = read_imu_csv(imu_dir / "data.csv")
        if not self.cameras and self.imu is None:
            raise InputError(self.root, "neither cam0 nor imu0 found")
        self.calibration = Calibration(T_base_imu=T_base_imu, cameras=cameras, imu_noise=imu_noise,
                                       source=str(self.root))
        gt_path = Path(config.gt_path) if config.gt_path else self.root / "state_groundtruth_estimate0" / "data.csv"
        if gt_path.is_file():
            self.ground_truth = read_asl_groundtruth(gt_path)
            self.ground_truth_source = str(gt_path)

    @staticmethod
    def _camera_calibration(path: Path) -> CameraCalibration:
        info = read_sensor_yaml(path)
        try:
            return CameraCalibration(
                intrinsics=tuple(float(v) for v in info["intrinsics"]),
                distortion_model=str(info["distortion_model"]),
                distortion=tuple(float(v) for v in info["distortion_coefficients"]),
                resolution=tuple(int(v) for v in info["resolution"]),
                T_base_cam=_matrix(info["T_BS"], path, "T_BS"),
                rate_hz=float(info["rate_hz"]) if "rate_hz" in info else None,
            )
        except KeyError as exc:
            raise InputError(path, f"missing camera calibration key {exc.args[0]}") from None

    def lidar_count(self) -> int:
        return 0

    def camera_count(self) -> int:
        return len(self.cameras["cam0"][0]) if "cam0" in self.cameras else 0

    def stream(self, start: int = 0, max_frames: int | None = None) -> Iterator[StreamItem]:
        """Camera frames of the selected range with the IMU samples up to each frame
        (IMU only when there are no cameras)."""
        if "cam0" not in self.cameras:
            if self.imu is not None:
                yield self.imu
            return
        stamps_ns, _ = self.cameras["cam0"]
        selected = frame_range(len(stamps_ns), start, max_frames)
        imu_cursor = 0
        if self.imu is not None:
            imu_cursor = int(np.searchsorted(self.imu.stamps, stamps_ns[selected.start] * NS, side="left"))
        for index in selected:
            stamp = stamps_ns[index] * NS
            if self.imu is not None:
                end = int(np.searchsorted(self.imu.stamps, stamp, side="right"))
                if end > imu_cursor:
                    yield ImuBatch(self.imu.stamps[imu_cursor:end], self.imu.gyro[imu_cursor:end],
                                   self.imu.accel[imu_cursor:end])
                    imu_cursor = end
            for cam_id, (cam_stamps, files) in self.cameras.items():
                match = np.flatnonzero(cam_stamps == stamps_ns[index])
                if match.size == 0:
                    continue
                file = files[int(match[0])]
                yield CameraFrame(stamp=float(stamp), cam_id=cam_id, path=file, load=partial(_read_gray, file))

    def summary(self) -> dict:
        info = super().summary()
        info["cameras"] = {k: len(v[0]) for k, v in self.cameras.items()}
        info["imu_samples"] = 0 if self.imu is None else len(self.imu)
        if self.ground_truth is not None:
            info["ground_truth"] = self.ground_truth_source
        return info


def _read_gray(path: Path) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise InputError(path, "unreadable image")
    return image


def read_asl_groundtruth(path: Path) -> Trajectory:
    """ASL state CSV (ns, p xyz, q wxyz, ...) -> ``T_world_body`` trajectory."""
    from scipy.spatial.transform import Rotation

    data = read_csv_rows(path, 8)
    check_increasing(data[:, 0], path, "ground-truth timestamps")
    poses = np.tile(np.eye(4), (data.shape[0], 1, 1))
    quat_xyzw = data[:, [5, 6, 7, 4]]
    poses[:, :3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
    poses[:, :3, 3] = data[:, 1:4]
    return Trajectory(data[:, 0] * NS, poses)
