"""The VIO backends side by side on real tracks: the full smoother (iSAM2 over every keyframe)
and the fixed-lag smoother (gtsam's IncrementalFixedLagSmoother), SE3 ATE and per-keyframe
latency (tracks in -> pose out; for stereo the PnP motion guess included).

    python bench/vio_backends.py [--out bench/results] [--lags 2,4,8] [--stereo-lags 0.5,1]
                                 [--recordings eqvio,kitti00]

Rows, each recording with every backend in one run:
- eqvio: EuRoC V1_01, 30 s of real mono tracks + IMU (gtsam's eqvio_processed_30s.csv, the data
  of bench/vio_eqvio.py), against vicon2gt; fixed lag at each of ``--lags`` (marginalised a
  second at a time, the default for mono VIO), at the first lag marginalising every keyframe and
  at the second sliding from the first keyframe (not waiting for the state to be observable).
- KITTI 00 frames 17-153: gtsam's real stereo tracks (bench/vio_kitti_stereo.py), vision only
  and with the real IMU (the clock offset and gyro noise measured against the VO, as that bench
  does), against the official GT; fixed lag at each of ``--stereo-lags``, and with the IMU at the
  last one with the tracks trimmed instead of turned into landmarks.
- The error-state EKF (MSCKF, ``vio.backend: ekf``) on both: on eqvio with its default window
  (11 clones), with 20 clones, and with 10 % of the observations moved by 30 px (the gate and
  the per-observation outlier drop, counted); on KITTI 00 stereo with the IMU (a filter needs it).
  Its latency is per camera frame (every frame is estimated), its ATE over every frame's filtered
  pose (a filter does not revise the past).
- eqvio with 1 s of its IMU removed, 15 s in (moving): the full smoother and the EKF, the camera
  carrying the steps the IMU does not cover (``imu_gap_keyframes`` / ``imu_gap_frames``).
Prints one table and writes ``vio_backends_<stamp>.json``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np
from bench_json import write_results
from rich.console import Console
from rich.table import Table
from vio_eqvio import DATA as SHARED
from vio_eqvio import run as run_eqvio
from vio_kitti_stereo import load_kitti00

from slam_app.config import DatasetConfig
from slam_app.datasets import open_dataset
from slam_app.datasets.tracks import read_eqvio_csv
from slam_app.evaluation import ate
from slam_app.imu.gyro_alignment import align_gyro, with_measured_gyro_noise
from slam_app.imu.preintegration import combined_params, static_init
from slam_app.trajectory import Trajectory
from slam_app.types import ImuBatch
from slam_app.vio.estimator import CameraRig, VioOptions, backend_summary
from slam_app.vio.msckf import MsckfEstimator, MsckfOptions, msckf_summary
from slam_app.vio.stereo_smoother import smooth_stereo, stereo_options

REPO = Path(__file__).resolve().parents[1]


def _row(recording: str, name: str, trajectory, reference, summary: dict, seconds_per_keyframe: float,
         wall_s: float) -> dict:
    result = ate(trajectory, reference, "se3", max_diff=0.005)
    errors = np.asarray(result.errors)
    tenths = [float(np.sqrt(np.mean(part**2))) for part in np.array_split(errors, 10)]
    return {"recording": recording, "variant": name, "ate_rmse_m": result.stats.rmse, "ate_max_m": result.stats.max,
            "ate_rmse_by_tenth_m": tenths, "ms_per_keyframe": 1e3 * seconds_per_keyframe, "wall_s": wall_s,
            **summary}


EUROC_FX_PX = 458.0  # cam0's focal length: the eqvio tracks are normalised


def eqvio_ekf(recording, noise, options: MsckfOptions, outlier_share: float = 0.0, seed: int = 7
              ) -> tuple[Trajectory, float, MsckfEstimator, int]:
    """The filter over the eqvio tracks (start as ``vio_eqvio.run``: the static start's attitude
    and gyro bias); ``outlier_share`` of the observations moved by 30 px in a random direction
    (seeded). Returns the trajectory, seconds per frame, the filter and the observations moved."""
    init = static_init(recording.imu, "eqvio imu")
    rig = CameraRig.mono(gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0), recording.T_imu_cam, recording.measurement_sigma)
    estimator = MsckfEstimator(combined_params(noise), rig, options)
    estimator.initialize(recording.frames[0][0], init.T_world_imu(), np.zeros(3), init.bias(), recording.frames[0][1])
    rng = np.random.default_rng(seed)
    moved = 0
    started = time.perf_counter()
    for stamp, observations in recording.frames[1:]:
        if outlier_share:
            observations = dict(observations)
            for landmark, (u, v) in list(observations.items()):
                if rng.random() < outlier_share:
                    angle = rng.uniform(0, 2 * np.pi)
                    observations[landmark] = (u + 30 / EUROC_FX_PX * np.cos(angle),
                                              v + 30 / EUROC_FX_PX * np.sin(angle))
                    moved += 1
        estimator.add_frame(stamp, observations, recording.imu)
    per_frame = (time.perf_counter() - started) / max(len(recording.frames) - 1, 1)
    stamps, poses = estimator.finish()
    return Trajectory(stamps, poses), per_frame, estimator, moved


def _ekf_summary(estimator: MsckfEstimator) -> dict:
    summary = msckf_summary(estimator)
    return {**summary, "keyframes": summary["frames"]}


def eqvio_rows(lags: list[float]) -> list[dict]:
    recording = read_eqvio_csv(Path(gtsam.__file__).parent / "Data" / "eqvio_processed_30s.csv")
    euroc = open_dataset(SHARED / "euroc_v101_micro",
                         DatasetConfig(gt_path=str(SHARED / "euroc_v101_micro" / "groundtruth_vicon2gt.csv")))
    noise = euroc.calibration.imu_noise
    variants = {"full": VioOptions()}
    for lag in lags:
        variants[f"fixed_lag {lag:g} s"] = VioOptions(backend="fixed_lag", lag_s=lag, marginalise_step_s=1.0)
    variants[f"fixed_lag {lags[0]:g} s, every keyframe"] = VioOptions(backend="fixed_lag", lag_s=lags[0],
                                                                  marginalise_step_s=0.0)
    variants[f"fixed_lag {lags[1]:g} s, sliding from the start"] = VioOptions(
        backend="fixed_lag", lag_s=lags[1], marginalise_step_s=1.0, observable_velocity_sigma=float("inf"))
    rows = []
    for name, options in variants.items():
        started = time.perf_counter()
        trajectory, per_keyframe, estimator = run_eqvio(recording, noise, options)
        rows.append(_row("eqvio mono VIO", name, trajectory, euroc.ground_truth, backend_summary(estimator),
                         per_keyframe, time.perf_counter() - started))
        Console().print(f"{rows[-1]['recording']}, {name}: ATE {rows[-1]['ate_rmse_m']:.4f} m")
    for name, options, share in (("ekf", MsckfOptions(), 0.0), ("ekf, 20 clones", MsckfOptions(max_clones=20), 0.0),
                                 ("ekf, 10 % of observations moved 30 px", MsckfOptions(), 0.1)):
        started = time.perf_counter()
        trajectory, per_frame, estimator, moved = eqvio_ekf(recording, noise, options, share)
        rows.append({**_row("eqvio mono VIO", name, trajectory, euroc.ground_truth, _ekf_summary(estimator),
                            per_frame, time.perf_counter() - started), "observations_moved": moved})
        Console().print(f"eqvio mono VIO, {name}: ATE {rows[-1]['ate_rmse_m']:.4f} m")
    gapped = without_imu(recording, IMU_GAP_FROM_START_S)
    started = time.perf_counter()
    trajectory, per_keyframe, estimator = run_eqvio(gapped, noise, VioOptions())
    summary = backend_summary(estimator)
    rows.append(_row("eqvio mono VIO", f"full, IMU gap {_gap_label()}", trajectory, euroc.ground_truth,
                     summary, per_keyframe, time.perf_counter() - started))
    started = time.perf_counter()
    trajectory, per_frame, estimator, _ = eqvio_ekf(gapped, noise, MsckfOptions())
    rows.append(_row("eqvio mono VIO", f"ekf, IMU gap {_gap_label()}", trajectory, euroc.ground_truth,
                     _ekf_summary(estimator), per_frame, time.perf_counter() - started))
    for row in rows[-2:]:
        Console().print(f"eqvio mono VIO, {row['variant']}: ATE {row['ate_rmse_m']:.4f} m")
    return rows


IMU_GAP_FROM_START_S = (15.0, 16.0)  # seconds after the first IMU sample: the platform is moving


def _gap_label() -> str:
    return f"{IMU_GAP_FROM_START_S[0]:g}-{IMU_GAP_FROM_START_S[1]:g} s"


def without_imu(recording, span_s: tuple[float, float]):
    """The recording with its IMU samples from ``span_s`` (s after the first sample) removed."""
    imu = recording.imu
    t0, t1 = imu.stamps[0] + span_s[0], imu.stamps[0] + span_s[1]
    kept = ~((imu.stamps >= t0) & (imu.stamps < t1))
    return replace(recording, imu=ImuBatch(imu.stamps[kept], imu.gyro[kept], imu.accel[kept]))


def kitti_rows(lags: list[float]) -> list[dict]:
    data = load_kitti00()
    frames = list(range(len(data.recording.frames)))[data.first_imu_frame:]
    vo = smooth_stereo(data.recording, data.stamps, frames, None, None, None).trajectory
    alignment = align_gyro(vo, data.imu, data.T_imu_cam[:3, :3])
    imu = data.imu.shifted(alignment.offset_s)
    params = combined_params(with_measured_gyro_noise(data.noise, alignment))
    rows = []
    for label, use_imu in (("KITTI 00 stereo VO", False), ("KITTI 00 stereo VIO", True)):
        variants = {"full": stereo_options(use_imu)}
        for lag in lags:
            variants[f"fixed_lag {lag:g} s"] = stereo_options(use_imu, "fixed_lag", lag)
        if use_imu:  # with the IMU the tracks become landmarks; trimmed instead:
            trimmed = stereo_options(use_imu, "fixed_lag", lags[-1])
            trimmed.window_tracks = "trim"
            variants[f"fixed_lag {lags[-1]:g} s, tracks trimmed"] = trimmed
        for name, options in variants.items():
            started = time.perf_counter()
            try:
                result = smooth_stereo(data.recording, data.stamps, frames, imu if use_imu else None,
                                       data.T_imu_cam if use_imu else None, params if use_imu else None,
                                       options=options)
            except RuntimeError as exc:  # gtsam: indeterminate system; a finding, reported
                rows.append({"recording": label, "variant": name, "error": str(exc).strip().splitlines()[0]})
                Console().print(f"{label}, {name}: failed: {rows[-1]['error']}")
                continue
            rows.append(_row(label, name, result.trajectory, data.reference,
                             backend_summary(result.estimator, result.latency_s), result.seconds_per_keyframe,
                             time.perf_counter() - started))
            Console().print(f"{label}, {name}: ATE {rows[-1]['ate_rmse_m']:.4f} m")
    started = time.perf_counter()
    result = smooth_stereo(data.recording, data.stamps, frames, imu, data.T_imu_cam, params, ekf=MsckfOptions())
    summary = _ekf_summary(result.estimator)  # its latency: the PnP guess is not needed, so the filter's own
    rows.append(_row("KITTI 00 stereo VIO", "ekf", result.trajectory, data.reference, summary,
                     result.seconds_per_keyframe, time.perf_counter() - started))
    Console().print(f"KITTI 00 stereo VIO, ekf: ATE {rows[-1]['ate_rmse_m']:.4f} m")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    parser.add_argument("--lags", default="2,4,8", help="fixed-lag windows (s) for the mono VIO")
    parser.add_argument("--stereo-lags", default="0.5,1", help="fixed-lag windows (s) for KITTI 00 stereo")
    parser.add_argument("--recordings", default="eqvio,kitti00", help="which rows: eqvio, kitti00 or both")
    args = parser.parse_args()
    chosen = set(args.recordings.split(","))
    if not chosen or chosen - {"eqvio", "kitti00"}:
        parser.error(f"--recordings takes eqvio and / or kitti00, not {args.recordings!r}")
    lags = [float(x) for x in args.lags.split(",")]
    if len(lags) < 2:
        parser.error("--lags needs at least two windows")
    rows = eqvio_rows(lags) if "eqvio" in chosen else []
    rows += kitti_rows([float(x) for x in args.stereo_lags.split(",")]) if "kitti00" in chosen else []
    table = Table(title="VIO backends on real tracks (SE3 ATE; latency = tracks in -> pose out)")
    for column in ("recording", "variant", "ATE m", "ATE first / last tenth", "latency ms median / p95 / max",
                   "ms / keyframe", "keyframes", "landmarks", "sliding from", "EKF tracks used / gated / obs dropped"):
        table.add_column(column)
    for row in rows:
        if "error" in row:
            table.add_row(row["recording"], row["variant"], "failed", row["error"][:60], "", "", "", "", "", "")
            continue
        latency = row.get("latency_ms", {})
        tenths = row["ate_rmse_by_tenth_m"]
        table.add_row(row["recording"], row["variant"], f"{row['ate_rmse_m']:.4f}",
                      f"{tenths[0]:.3f} / {tenths[-1]:.3f}",
                      f"{latency.get('median', 0):.1f} / {latency.get('p95', 0):.1f} / {latency.get('max', 0):.1f}",
                      f"{row['ms_per_keyframe']:.1f}", str(row["keyframes"]), str(row.get("landmarks", "")),
                      str(row.get("sliding_from_keyframe", "")),
                      f"{row['tracks_used']} / {row['tracks_rejected']} / {row['observations_dropped']}"
                      if row.get("backend") == "ekf" else "")
    Console(width=170).print(table)
    path = write_results(args.out, "vio_backends", {"rows": rows})
    Console().print(f"wrote {path}")


if __name__ == "__main__":
    main()
