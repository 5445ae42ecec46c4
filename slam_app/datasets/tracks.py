"""Recorded feature tracks: the gtsam EqVIO replay CSV (``eqvio_processed_30s.csv``, + IMU) and
gtsam's rectified stereo tracks (``VO_stereo_factors00.txt``), the latter as a recording's camera
stream (``StereoTrackStream``)."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from slam_app.errors import InputError
from slam_app.types import ImuBatch, StereoCalibration


@dataclass(frozen=True, eq=False)
class TrackRecording:
    """IMU samples, camera frames (stamp, {landmark id: normalised (x, y)}), the camera pose in
    the IMU frame ``T_imu_cam`` and the normalised-coordinate noise sigma."""

    imu: ImuBatch
    frames: list[tuple[float, dict[int, tuple[float, float]]]]
    T_imu_cam: np.ndarray
    measurement_sigma: float
    meta: dict


def read_eqvio_csv(path: str | Path) -> TrackRecording:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "track file not found")
    meta: dict[str, str] = {}
    imu_rows = []
    frames: dict[int, tuple[float, dict[int, tuple[float, float]]]] = {}
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        for row in reader:
            kind = row["row_type"]
            if kind == "meta":
                meta[row["key"]] = row["value"]
            elif kind == "imu":
                imu_rows.append([float(row[k]) for k in ("t_abs", "gx", "gy", "gz", "ax", "ay", "az")])
            elif kind == "vision_feature":
                frame = int(row["frame_idx"])
                stamp = float(row["t_abs"])
                frames.setdefault(frame, (stamp, {}))[1][int(row["landmark_id"])] = (
                    float(row["u_norm"]), float(row["v_norm"]))
    if not imu_rows or not frames:
        raise InputError(path, "no imu or vision_feature rows")
    if meta.get("measurement_space") != "normalized":
        raise InputError(path, f"measurement_space {meta.get('measurement_space')!r}, expected 'normalized'")
    imu = np.asarray(imu_rows)
    try:
        q = [float(meta[f"T_ci_q{c}"]) for c in "xyzw"]
        t = [float(meta[f"T_ci_t{c}"]) for c in "xyz"]
    except KeyError as exc:
        raise InputError(path, f"missing camera extrinsic {exc.args[0]}") from None
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q).as_matrix()
    T[:3, 3] = t
    sigma = float(np.sqrt(float(meta.get("eqf.measurement_noise_variance_norm", 1e-4))))
    ordered = [frames[k] for k in sorted(frames)]
    return TrackRecording(ImuBatch(imu[:, 0], imu[:, 1:4], imu[:, 4:7]), ordered, T, sigma, meta)


@dataclass(frozen=True, eq=False)
class StereoTrackRecording:
    """Rectified stereo tracks: frames as (frame index, {landmark id: (u_left, u_right, v) px})."""

    calibration: StereoCalibration
    frames: list[tuple[int, dict[int, tuple[float, float, float]]]]


def read_gtsam_stereo_factors(factors_path: str | Path, calibration_path: str | Path) -> StereoTrackRecording:
    """gtsam's stereo VO files (``VO_stereo_factors00.txt``: ``frame landmark uL uR v X Y Z`` per
    row, the trailing camera-frame point unused here; ``VO_calibration00.txt``: ``fx fy s cx cy
    baseline``)."""
    factors_path, calibration_path = Path(factors_path), Path(calibration_path)
    for path in (factors_path, calibration_path):
        if not path.is_file():
            raise InputError(path, "file not found")
    try:
        values = np.loadtxt(calibration_path, dtype=np.float64).ravel()
        rows = np.loadtxt(factors_path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise InputError(factors_path, f"not a numeric table: {str(exc).splitlines()[0]}") from None
    if values.size != 6:
        raise InputError(calibration_path, f"expected 6 numbers (fx fy s cx cy baseline), got {values.size}")
    if rows.shape[0] == 0 or rows.shape[1] < 5:
        raise InputError(factors_path, "expected rows 'frame landmark uL uR v [X Y Z]'")
    if not np.isfinite(rows[:, :5]).all():
        raise InputError(factors_path, "non-finite measurement")
    frames: dict[int, dict[int, tuple[float, float, float]]] = {}
    for frame, landmark, u_left, u_right, v in rows[:, :5]:
        frames.setdefault(int(frame), {})[int(landmark)] = (float(u_left), float(u_right), float(v))
    calibration = StereoCalibration(*(float(v) for v in values))
    return StereoTrackRecording(calibration, [(k, frames[k]) for k in sorted(frames)])


@dataclass(frozen=True, eq=False)
class StereoTrackStream:
    """A recording's stereo camera as tracks: ``recording``'s frames, each frame number's stamp on
    the recording's clock (``stamps[frame number]``), the left camera in the base frame
    ``T_base_cam`` (the IMU's, where there is one) and the pixel noise of an observation."""

    recording: StereoTrackRecording
    stamps: np.ndarray
    T_base_cam: np.ndarray
    sigma_px: float
    source: str

    def frame_stamps(self) -> np.ndarray:
        return self.stamps[[frame for frame, _ in self.recording.frames]]


def read_sim_stereo(cam_dir: str | Path, sigma_px: float | None = None) -> tuple[StereoTrackRecording, np.ndarray,
                                                                                  np.ndarray, float]:
    """The simulator's stereo observations (``cam/observations.csv``: frame, stamp, landmark,
    u0, v0, u1, v1 px; ``cam/calibration.yaml``): the recording (v from the left image), each
    frame number's stamp, ``T_body_cam0`` and the pixel noise (``sigma_px``, else the file's)."""
    import yaml  # (only for this)

    cam_dir = Path(cam_dir)
    observations_path, calibration_path = cam_dir / "observations.csv", cam_dir / "calibration.yaml"
    for path in (observations_path, calibration_path):
        if not path.is_file():
            raise InputError(path, "file not found")
    try:
        calib = yaml.safe_load(calibration_path.read_text())
        fx, fy, cx, cy = (float(v) for v in calib["intrinsics"])
        calibration = StereoCalibration(fx, fy, 0.0, cx, cy, float(calib["baseline_m"]))
        T_body_cam0 = np.asarray(calib["T_body_cam0"], dtype=np.float64).reshape(4, 4)
        noise = float(calib["pixel_noise"])
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        raise InputError(calibration_path, f"not a simulator stereo calibration: {exc}") from None
    try:
        rows = np.loadtxt(observations_path, delimiter=",", comments="#", ndmin=2)
    except ValueError as exc:
        raise InputError(observations_path, f"not a numeric table: {str(exc).splitlines()[0]}") from None
    if rows.shape[0] == 0 or rows.shape[1] != 7 or not np.isfinite(rows).all():
        raise InputError(observations_path, "expected finite rows 'frame,stamp,landmark,u0,v0,u1,v1'")
    numbers = rows[:, 0].astype(np.int64)
    stamps = np.full(int(numbers.max()) + 1, np.nan)
    stamps[numbers] = rows[:, 1]
    frames: dict[int, dict[int, tuple[float, float, float]]] = {}
    for frame, landmark, u_left, v_left, u_right in zip(numbers.tolist(), rows[:, 2].astype(np.int64).tolist(),
                                                        rows[:, 3].tolist(), rows[:, 4].tolist(), rows[:, 5].tolist()):
        frames.setdefault(frame, {})[landmark] = (u_left, u_right, v_left)
    return (StereoTrackRecording(calibration, [(k, frames[k]) for k in sorted(frames)]), stamps, T_body_cam0,
            noise if sigma_px is None else sigma_px)
