"""Stereo VO and stereo VIO on real KITTI 00 stereo tracks (gtsam's VO_stereo_factors00.txt,
frames 0-153) with the real KITTI IMU, against the official KITTI 00 ground truth.

    python bench/vio_kitti_stereo.py --out DIR

Structureless stereo factors (gtsam SmartProjectionRigFactor over the rectified pair) in the
iSAM2 smoother of slam_app.vio; the initial guess per frame is a RANSAC 3D-3D fit of the
stereo points (no ground truth is used). The IMU (100 Hz, clock offset from the data README:
IMU time = 46534.47837579 + 0.51 + t_gt) has a 1.9 s gap at the start, so the VIO starts at the
first frame with IMU coverage; VO is evaluated over all frames and over the VIO's frames.

Two VIO runs: with the data sheet's noise and the README's clock offset, and "calibrated": the
camera-IMU offset and the gyro's effective noise measured against the VO's own rotations
(``slam_app.imu.gyro_alignment``; no ground truth is used).
Writes vo_tum.txt, vio_tum.txt, vio_calibrated_tum.txt (cam0 poses, seconds of KITTI 00
times.txt) and vio_kitti_stereo.json into DIR.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np
from rich.console import Console
from rich.table import Table

from slam_app.datasets.kitti_raw import T_camrect_imu, imu_clock_offset, read_imu_noise, read_imu_table
from slam_app.datasets.tracks import StereoTrackRecording, read_gtsam_stereo_factors
from slam_app.evaluation import ate
from slam_app.imu.gyro_alignment import GyroAlignment, align_gyro, with_measured_gyro_noise
from slam_app.imu.preintegration import combined_params
from slam_app.trajectory import Trajectory, format_tum, read_kitti_poses
from slam_app.types import ImuBatch, ImuNoise
from slam_app.vio.stereo_smoother import SmoothedStereo, first_covered_frame, smooth_stereo

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data" / "kitti00_imu_gps_gt"
GTSAM_DATA = Path(gtsam.__file__).parent / "Data"


@dataclass(frozen=True)
class Kitti00Stereo:
    recording: StereoTrackRecording
    stamps: np.ndarray  # KITTI 00 times.txt, s, per frame number
    reference: Trajectory  # the official GT (cam0)
    imu: ImuBatch  # on the camera clock by the README's offset
    noise: ImuNoise  # the data sheet's
    T_imu_cam: np.ndarray
    readme_offset_s: float
    first_imu_frame: int  # index into recording.frames: the first one the IMU covers


def load_kitti00() -> Kitti00Stereo:
    """gtsam's KITTI 00 stereo tracks with the shared data's IMU, calibration and GT."""
    recording = read_gtsam_stereo_factors(GTSAM_DATA / "VO_stereo_factors00.txt", GTSAM_DATA / "VO_calibration00.txt")
    stamps = np.loadtxt(DATA / "KITTI_00_gt_times.txt")
    raw_calib = DATA / "calib_2011_10_03_imu_velo_cam.txt"
    offset = imu_clock_offset(raw_calib)
    imu = read_imu_table(DATA / "KittiEquivBiasedImu.txt", time_offset_s=offset)
    return Kitti00Stereo(recording, stamps, Trajectory(stamps, read_kitti_poses(DATA / "KITTI_00_gt.txt")), imu,
                         read_imu_noise(DATA / "KittiEquivBiasedImu_metadata.txt"),
                         np.linalg.inv(T_camrect_imu(raw_calib, DATA / "calib_odometry_seq00.txt")), offset,
                         first_covered_frame(recording, stamps, imu))


@dataclass(frozen=True)
class CalibratedVio:
    result: SmoothedStereo
    alignment: GyroAlignment  # the gyro against the VO's rotations
    noise: ImuNoise  # the data sheet's, the gyro's white noise measured


def calibrated_vio(data: Kitti00Stereo, frames: list[int], vo: Trajectory) -> CalibratedVio:
    """Stereo VIO over ``frames`` with the camera-IMU offset and the gyro's effective noise
    measured against ``vo`` (the VO's own rotations; no ground truth is used)."""
    alignment = align_gyro(vo, data.imu, data.T_imu_cam[:3, :3])
    noise = with_measured_gyro_noise(data.noise, alignment)
    result = smooth_stereo(data.recording, data.stamps, frames, data.imu.shifted(alignment.offset_s), data.T_imu_cam,
                           combined_params(noise))
    return CalibratedVio(result, alignment, noise)


def _pair(result) -> tuple[Trajectory, float]:
    return result.trajectory, result.seconds_per_keyframe


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    data = load_kitti00()
    recording, stamps, reference, imu, noise, T_imu_cam = (data.recording, data.stamps, data.reference, data.imu,
                                                          data.noise, data.T_imu_cam)
    offset, params, k0 = data.readme_offset_s, combined_params(noise), data.first_imu_frame
    all_frames = list(range(len(recording.frames)))
    covered = all_frames[k0:]
    vo_all, vo_all_time = _pair(smooth_stereo(recording, stamps, all_frames, None, None, None))
    vo, vo_time = _pair(smooth_stereo(recording, stamps, covered, None, None, None))
    vio, vio_time = _pair(smooth_stereo(recording, stamps, covered, imu, T_imu_cam, params))
    calibrated = calibrated_vio(data, covered, vo)
    alignment, calibrated_noise = calibrated.alignment, calibrated.noise
    vio_cal, vio_cal_time = _pair(calibrated.result)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "vo_tum.txt").write_text(format_tum(vo_all))
    (args.out / "vio_tum.txt").write_text(format_tum(vio))
    (args.out / "vio_calibrated_tum.txt").write_text(format_tum(vio_cal))
    first_frame = recording.frames[k0][0]
    rows = {"vo_frames_0_153": (vo_all, vo_all_time), f"vo_frames_{first_frame}_153": (vo, vo_time),
            f"vio_frames_{first_frame}_153": (vio, vio_time),
            f"vio_calibrated_frames_{first_frame}_153": (vio_cal, vio_cal_time)}
    table = Table(title="KITTI 00 real stereo tracks (+ real IMU), ATE against the KITTI GT (SE3)")
    for column in ("estimator", "ATE rmse m", "ATE max m", "Sim3 ATE m", "keyframes", "path m", "ms / keyframe"):
        table.add_column(column)
    results = {"vio_first_frame": int(first_frame),
               "gyro_alignment": {"readme_offset_s": offset, "measured_extra_offset_s": alignment.offset_s,
                                  "residual_mrad_per_frame": (1e3 * alignment.residual_rad).tolist(),
                                  "measured_gyro_density": alignment.gyro_noise_density,
                                  "data_sheet_gyro_density": noise.gyro_noise_density,
                                  "used_gyro_density": calibrated_noise.gyro_noise_density}}
    for name, (trajectory, seconds) in rows.items():
        result = ate(trajectory, reference, "se3", max_diff=0.005)
        sim3 = ate(trajectory, reference, "sim3", max_diff=0.005)
        results[name] = {"ate_rmse_m": result.stats.rmse, "ate_max_m": result.stats.max,
                         "ate_sim3_rmse_m": sim3.stats.rmse, "keyframes": len(trajectory),
                         "path_m": trajectory.path_length(), "ms_per_keyframe": 1e3 * seconds}
        table.add_row(name, f"{result.stats.rmse:.4f}", f"{result.stats.max:.3f}", f"{sim3.stats.rmse:.4f}",
                      str(len(trajectory)),
                      f"{trajectory.path_length():.1f}", f"{1e3 * seconds:.1f}")
    Console().print(table)
    Console().print(f"gyro vs VO: clock offset {offset:.5f} {alignment.offset_s:+.4f} s, residual "
                    f"{np.round(1e3 * alignment.residual_rad, 3).tolist()} mrad per frame, gyro density "
                    f"{alignment.gyro_noise_density:.2e} (data sheet {noise.gyro_noise_density:.2e}) rad/s/sqrt(Hz)")
    (args.out / "vio_kitti_stereo.json").write_text(json.dumps(results, indent=2))
    Console().print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
