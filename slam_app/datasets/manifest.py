"""A recording manifest: one YAML file that binds streams from separate files to one clock.

    slam_app_recording: 1          # marks the file as a manifest (format version)
    description: KITTI 00 ...
    lidar:                         # optional: any lidar loader's path
      path: ../kitti_hdl64_101     # relative paths are relative to the manifest
      loader: kitti                # optional (guessed from the path)
      stamps: times.txt            # optional: scan stamps replacing the loader's (first N lines)
      clock_offset_s: 0.0          # this stream's clock minus the recording's (s)
    imu:
      path: imu.txt
      format: gtsam_kitti          # gtsam_kitti (Time dt accel gyro) | euroc_csv (ns, gyro, accel)
                                   # | rosbag (a bag's sensor_msgs/Imu messages; topic: /imu)
      clock_offset_s: 46534.988
      noise_file: metadata.txt     # gtsam's KITTI metadata; or noise: {gyro_noise_density: ...}
    gps:
      path: gps.txt                # Time,X,Y,Z (m, local Cartesian, z up)
      clock_offset_s: 46534.988
      lever_arm_m: [0, 0, 0]       # the antenna in the IMU frame
      sigma_m: 0.3                 # each fix's noise, per axis
    camera:                        # a rectified stereo pair as recorded tracks
      format: gtsam_stereo_factors # gtsam's VO_stereo_factors: frame landmark uL uR v [X Y Z]
      path: gtsam_data:VO_stereo_factors00.txt   # gtsam_data: = the installed gtsam's Data folder
      calibration: gtsam_data:VO_calibration00.txt  # fx fy skew cx cy baseline
      stamps: times.txt            # one stamp per frame number (line n = frame n)
      clock_offset_s: 0.0
      sigma_px: 1.0                # an observation's noise
    T_imu_lidar: [[...], ...]      # 4x4, the lidar in the IMU frame
    T_imu_camera: [[...], ...]     # 4x4, the left camera in the IMU frame (the base frame: with no
                                   # IMU, the frame T_imu_lidar places the lidar in)
    ground_truth:
      path: poses.txt
      format: kitti                # kitti (12 columns, with stamps:) | tum
      stamps: times.txt
      clock_offset_s: 0.0
      T_pose_imu: [[...], ...]     # the IMU in the frame whose poses the file holds

Every stream is moved onto the recording's clock (``stamp - clock_offset_s``); streams whose
time ranges do not overlap are an error, as are unknown keys, missing files and transforms that
are not rigid. An IMU without noise densities gets data-sheet defaults of a MEMS IMU, with a
warning.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from slam_app.config import DatasetConfig
from slam_app.datasets.base import Dataset, StreamItem, check_increasing, read_stamp_list
from slam_app.datasets.euroc import read_imu_csv
from slam_app.datasets.gps_table import read_gps_table
from slam_app.datasets.kitti_raw import read_imu_noise, read_imu_table
from slam_app.datasets.rosbag import read_imu_topic
from slam_app.datasets.tracks import StereoTrackStream, read_gtsam_stereo_factors
from slam_app.errors import InputError
from slam_app.trajectory import Trajectory, read_trajectory
from slam_app.types import MEMS_DATASHEET_NOISE, Calibration, ImuBatch, ImuNoise, LidarScan

log = logging.getLogger(__name__)

MARKER = "slam_app_recording"
GTSAM_DATA = "gtsam_data:"  # a path prefix: the installed gtsam's Data folder


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _rigid(value: list[list[float]] | None) -> list[list[float]] | None:
    if value is None:
        return None
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"a transform is 4x4, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise ValueError("a transform holds a non-finite value")
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
        raise ValueError(f"a transform's last row is 0 0 0 1, got {T[3].tolist()}")
    R = T[:3, :3]
    error = np.abs(R.T @ R - np.eye(3)).max()
    if error > 1e-4 or np.linalg.det(R) < 0:
        raise ValueError(f"the upper-left 3x3 is not a rotation (|R^T R - I| = {error:.2g}, "
                         f"det {np.linalg.det(R):.3f})")
    return value


class _Stream(_Strict):
    path: str
    clock_offset_s: float = Field(0.0, description="this stream's clock minus the recording's (s)")


class LidarStream(_Stream):
    loader: str | None = None
    stamps: str | None = Field(None, description="scan stamps (one a line) replacing the loader's; the first N")


class ImuNoiseSpec(_Strict):
    gyro_noise_density: float = Field(gt=0)
    gyro_random_walk: float = Field(gt=0)
    accel_noise_density: float = Field(gt=0)
    accel_random_walk: float = Field(gt=0)


class ImuStream(_Stream):
    format: Literal["gtsam_kitti", "euroc_csv", "rosbag"]
    topic: str | None = Field(None, description="rosbag: the sensor_msgs/Imu topic (None: the one with most messages)")
    noise: ImuNoiseSpec | None = None
    noise_file: str | None = Field(None, description="gtsam's KittiEquivBiasedImu_metadata.txt layout")


class GpsStream(_Stream):
    format: Literal["gtsam_csv"] = "gtsam_csv"
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sigma_m: float | None = Field(None, gt=0, description="a fix's noise per axis (m); None: gps_ins.gps_sigma_m")


class CameraStream(_Stream):
    format: Literal["gtsam_stereo_factors"]
    calibration: str = Field(description="gtsam's VO_calibration layout: fx fy skew cx cy baseline")
    stamps: str = Field(description="one stamp per frame number (line n = frame n)")
    sigma_px: float = Field(1.0, gt=0, description="an observation's noise (px)")


class GroundTruthSpec(_Stream):
    format: Literal["kitti", "tum"]
    stamps: str | None = None
    T_pose_imu: list[list[float]] | None = None

    _rigid = field_validator("T_pose_imu")(classmethod(lambda cls, v: _rigid(v)))


class ManifestSpec(_Strict):
    slam_app_recording: Literal[1]
    description: str = ""
    lidar: LidarStream | None = None
    imu: ImuStream | None = None
    gps: GpsStream | None = None
    camera: CameraStream | None = None
    T_imu_lidar: list[list[float]] | None = None
    T_imu_camera: list[list[float]] | None = None
    ground_truth: GroundTruthSpec | None = None

    _rigid = field_validator("T_imu_lidar", "T_imu_camera")(classmethod(lambda cls, v: _rigid(v)))


def read_manifest_spec(path: Path) -> ManifestSpec:
    """The manifest's YAML, validated: one-line InputErrors naming the key."""
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read: {exc}") from None
    except yaml.YAMLError as exc:
        raise InputError(path, f"not YAML: {str(exc).splitlines()[0]}") from None
    if not isinstance(data, dict) or MARKER not in data:
        raise InputError(path, f"not a recording manifest (no top-level '{MARKER}: 1')")
    try:
        return ManifestSpec.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"])
        message = "unknown key" if first["type"] == "extra_forbidden" else first["msg"]
        raise InputError(path, f"{where}: {message}") from None


class ManifestDataset(Dataset):
    name = "manifest"
    description = ("recording manifest (.yaml with 'slam_app_recording: 1'): a lidar loader's path, IMU and GPS "
                   "files, stereo camera tracks, stamps, clock offsets, T_imu_lidar, T_imu_camera, IMU noise, "
                   "lever arm, ground truth; one clock")

    @classmethod
    def accepts(cls, path: Path) -> bool:
        if not (path.is_file() and path.suffix.lower() in (".yaml", ".yml")):
            return False
        try:
            head = path.read_text(errors="replace")[:4096]
        except OSError:
            return False
        return any(line.startswith(f"{MARKER}:") for line in head.splitlines())

    def __init__(self, path: Path, config: DatasetConfig) -> None:
        super().__init__(path, config)
        self.spec = read_manifest_spec(self.path)
        self.root = self.path.parent
        spec = self.spec
        if spec.gps is not None and spec.imu is None:
            raise InputError(self.path, "gps: GPS fixes need an imu stream to fuse with")
        if spec.camera is not None and spec.lidar is None:
            raise InputError(self.path, "camera: a camera stream is fused with a lidar stream (add lidar:)")
        if spec.lidar is None and spec.imu is None:
            raise InputError(self.path, "names neither a lidar nor an IMU stream")
        if spec.camera is not None and spec.T_imu_camera is None:
            raise InputError(self.path, "T_imu_camera: needed with a camera stream")
        if spec.camera is not None and spec.imu is None and spec.T_imu_lidar is None:
            raise InputError(self.path, "T_imu_lidar: needed with a camera stream (with T_imu_camera it places "
                                        "the camera relative to the lidar)")
        self.lidar: Dataset | None = None
        self.scan_stamps: np.ndarray | None = None
        self.lidar_offset_s = 0.0
        if spec.lidar is not None:
            self._open_lidar(spec.lidar)
        imu_noise = None
        if spec.imu is not None:
            self.imu, imu_noise = self._read_imu(spec.imu)
        if spec.gps is not None:
            gps_path = self._file(spec.gps.path, "gps.path")
            self.gps = read_gps_table(gps_path, spec.gps.clock_offset_s)
            if len(self.gps) < 2:
                raise InputError(gps_path, f"{len(self.gps)} GPS fix: at least 2 are needed")
        if spec.camera is not None:
            self.stereo_tracks = self._read_camera(spec.camera, np.asarray(spec.T_imu_camera, dtype=np.float64))
        T_imu_lidar = None if spec.T_imu_lidar is None else np.asarray(spec.T_imu_lidar, dtype=np.float64)
        if self.lidar is not None and self.imu is not None and T_imu_lidar is None:
            raise InputError(self.path, "T_imu_lidar: needed with both a lidar and an IMU stream")
        self.calibration = Calibration(
            T_base_lidar=T_imu_lidar, T_base_imu=np.eye(4) if self.imu is not None else None, imu_noise=imu_noise,
            gps_lever_arm=None if spec.gps is None else np.asarray(spec.gps.lever_arm_m, dtype=np.float64),
            gps_sigma_m=None if spec.gps is None else spec.gps.sigma_m, source=str(self.path))
        self._check_overlap()
        if spec.ground_truth is not None:
            self._read_ground_truth(spec.ground_truth, T_imu_lidar)
        elif self.lidar is not None and self.lidar.ground_truth is not None and spec.lidar.stamps is None:
            inner = self.lidar.ground_truth  # on the lidar loader's clock, as its scans
            self.ground_truth = Trajectory(inner.stamps - spec.lidar.clock_offset_s, inner.poses)
            self.ground_truth_source = self.lidar.ground_truth_source

    # -- streams --------------------------------------------------------------------------

    def _file(self, value: str, key: str) -> Path:
        path = Path(value).expanduser()
        path = path if path.is_absolute() else self.root / path
        if not path.exists():
            raise InputError(self.path, f"{key}: {path} does not exist")
        return path

    def _data_file(self, value: str, key: str) -> Path:
        """:meth:`_file`, where ``gtsam_data:NAME`` names a file of the installed gtsam's Data folder."""
        if not value.startswith(GTSAM_DATA):
            return self._file(value, key)
        import gtsam  # (only for this)

        path = Path(gtsam.__file__).parent / "Data" / value[len(GTSAM_DATA):]
        if not path.is_file():
            raise InputError(self.path, f"{key}: {path} (in the installed gtsam's Data folder) does not exist")
        return path

    def _read_camera(self, stream: CameraStream, T_imu_camera: np.ndarray) -> StereoTrackStream:
        tracks_path = self._data_file(stream.path, "camera.path")
        recording = read_gtsam_stereo_factors(tracks_path, self._data_file(stream.calibration, "camera.calibration"))
        stamps_path = self._data_file(stream.stamps, "camera.stamps")
        stamps = read_stamp_list(stamps_path)
        last = recording.frames[-1][0]
        if recording.frames[0][0] < 0 or stamps.shape[0] <= last:
            raise InputError(stamps_path, f"{stamps.shape[0]} stamps, but the tracks reach frame {last}")
        check_increasing(stamps, stamps_path)
        return StereoTrackStream(recording, stamps - stream.clock_offset_s, T_imu_camera, stream.sigma_px,
                                 str(tracks_path))

    def _open_lidar(self, stream: LidarStream) -> None:
        from slam_app.datasets import open_dataset  # (the registry imports this module)

        inner = self.config.model_copy(update={"name": stream.loader})
        self.lidar = open_dataset(self._file(stream.path, "lidar.path"), inner)
        self.lidar_offset_s = stream.clock_offset_s
        count = self.lidar.lidar_count()
        if count == 0:
            raise InputError(self.path, f"lidar.path: {stream.path} holds no lidar scans")
        if stream.stamps is not None:
            stamps_path = self._file(stream.stamps, "lidar.stamps")
            stamps = read_stamp_list(stamps_path)
            if stamps.shape[0] < count:
                raise InputError(stamps_path, f"{stamps.shape[0]} stamps for {count} scans")
            stamps = stamps[:count]
            check_increasing(stamps, stamps_path)
            self.scan_stamps = stamps - stream.clock_offset_s
            self.nominal_stamps = False
        else:
            self.nominal_stamps = self.lidar.nominal_stamps

    def _read_imu(self, stream: ImuStream) -> tuple[ImuBatch, ImuNoise]:
        path = self._file(stream.path, "imu.path")
        if stream.topic is not None and stream.format != "rosbag":
            raise InputError(self.path, f"imu.topic is for format rosbag, not {stream.format}")
        if stream.format == "gtsam_kitti":
            imu = read_imu_table(path, time_offset_s=stream.clock_offset_s)
            check_increasing(imu.stamps, path, "IMU timestamps")
        elif stream.format == "rosbag":
            imu, _ = read_imu_topic(path, stream.topic)
            imu = imu.shifted(stream.clock_offset_s)
        else:
            imu = read_imu_csv(path, time_offset_s=stream.clock_offset_s)
        if len(imu) < 2:
            raise InputError(path, f"{len(imu)} IMU sample: at least 2 are needed")
        if stream.noise is not None and stream.noise_file is not None:
            raise InputError(self.path, "imu: give noise or noise_file, not both")
        if stream.noise is not None:
            noise = ImuNoise(**stream.noise.model_dump())
        elif stream.noise_file is not None:
            noise = read_imu_noise(self._file(stream.noise_file, "imu.noise_file"))
        else:
            noise = MEMS_DATASHEET_NOISE
            log.warning("%s: imu has no noise densities; using a MEMS data sheet's (gyro %.1e rad/s/sqrt(Hz), "
                        "accel %.1e m/s^2/sqrt(Hz)): give imu.noise for yours", self.path,
                        noise.gyro_noise_density, noise.accel_noise_density)
        return imu, dataclasses.replace(noise, rate_hz=noise.rate_hz or float(1.0 / np.median(np.diff(imu.stamps))))

    def _time_ranges(self) -> dict[str, tuple[float, float]]:
        ranges = {}
        stamps = self.lidar_stamps()
        if stamps is not None:
            ranges["lidar"] = (float(stamps[0]), float(stamps[-1]))
        if self.imu is not None:
            ranges["imu"] = (float(self.imu.stamps[0]), float(self.imu.stamps[-1]))
        if self.gps is not None:
            ranges["gps"] = (float(self.gps.stamps[0]), float(self.gps.stamps[-1]))
        if self.stereo_tracks is not None:
            frames = self.stereo_tracks.frame_stamps()
            ranges["camera"] = (float(frames[0]), float(frames[-1]))
        return ranges

    def _check_overlap(self) -> None:
        ranges = self._time_ranges()
        names = list(ranges)
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                (a0, a1), (b0, b1) = ranges[a], ranges[b]
                if min(a1, b1) <= max(a0, b0):
                    raise InputError(self.path, f"the {a} stream ({a0:.3f}-{a1:.3f} s) and the {b} stream "
                                                f"({b0:.3f}-{b1:.3f} s) do not overlap on the recording's clock: "
                                                "check their clock_offset_s")

    def _read_ground_truth(self, spec: GroundTruthSpec, T_imu_lidar: np.ndarray | None) -> None:
        path = self._file(spec.path, "ground_truth.path")
        stamps = None
        if spec.format == "kitti":
            if spec.stamps is None:
                raise InputError(self.path, "ground_truth.stamps: a KITTI pose file needs its stamps file")
            stamps_path = self._file(spec.stamps, "ground_truth.stamps")
            stamps = read_stamp_list(stamps_path)
        trajectory = read_trajectory(path, stamps=stamps)
        trajectory = Trajectory(trajectory.stamps - spec.clock_offset_s, trajectory.poses)
        T_pose_imu = np.eye(4) if spec.T_pose_imu is None else np.asarray(spec.T_pose_imu, dtype=np.float64)
        if self.lidar is not None:
            T_pose_body = T_pose_imu @ (T_imu_lidar if T_imu_lidar is not None else np.eye(4))
            self.ground_truth_frame = "lidar"
        else:
            T_pose_body = T_pose_imu
            self.ground_truth_frame = "base"
        self.ground_truth = trajectory.transformed(None, T_pose_body)
        self.ground_truth_source = f"{path} (moved to the {self.ground_truth_frame} frame by the manifest)"

    # -- Dataset --------------------------------------------------------------------------

    def lidar_count(self) -> int:
        return 0 if self.lidar is None else self.lidar.lidar_count()

    def lidar_stamps(self) -> np.ndarray | None:
        """On the recording's clock: the manifest's stamps file, else the loader's moved by the offset."""
        if self.scan_stamps is not None:
            return self.scan_stamps
        inner = None if self.lidar is None else self.lidar.lidar_stamps()
        return None if inner is None else inner - self.lidar_offset_s

    def camera_count(self) -> int:
        return 0

    def no_lidar_reason(self) -> str:
        if self.gps is None:
            return "the manifest names no lidar stream, and an IMU alone cannot be mapped (add gps: for GPS-INS)"
        return "no lidar stream"

    def stream(self, start: int = 0, max_frames: int | None = None) -> Iterator[StreamItem]:
        if self.lidar is None:
            return
        for item in self.lidar.stream(start, max_frames):
            if isinstance(item, LidarScan):
                if self.scan_stamps is not None:
                    item = dataclasses.replace(item, stamp=float(self.scan_stamps[item.index]))
                elif self.lidar_offset_s:
                    item = dataclasses.replace(item, stamp=item.stamp - self.lidar_offset_s)
            yield item

    def summary(self) -> dict:
        info = super().summary()
        info.update(imu_samples=0 if self.imu is None else len(self.imu), gps_fixes=0 if self.gps is None
                    else len(self.gps), camera_frames=0 if self.stereo_tracks is None
                    else len(self.stereo_tracks.recording.frames), time_ranges_s=self._time_ranges(),
                    lidar=None if self.lidar is None else self.lidar.summary())
        return info
