"""Recorded feature tracks + IMU: the gtsam EqVIO replay CSV (``eqvio_processed_30s.csv``)."""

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
