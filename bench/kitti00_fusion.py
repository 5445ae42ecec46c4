"""Real KITTI 00 fusion (``../shared/data/kitti00_imu_gps_gt``): GPS-INS with no lidar over the
whole drive (470 s, 3.7 km, 100 Hz IMU, 1 Hz GPS) beside gtsam's own IMUKittiExampleGPS run on
the same files, against the official KITTI 00 ground truth.

    python bench/kitti00_fusion.py [--out bench/results]

Reference: the GT cam0 poses times ``T_cam_imu`` (raw calibration IMU -> velo -> rectified cam0),
stamped on the IMU clock (the calibration file's ``46534.47837579 + 0.51 + t_gt``), slerped onto
each estimate's states (one per GPS fix). Columns: SE3 ATE (positions of the IMU), RPE rotation
between consecutive states (1 s), ms per state (the whole run over its states), fixes gated, and
for ours the bias random-walk factor over the data sheet's that the GPS innovations chose
(:func:`slam_app.graph.gps_ins.calibrate_bias_walk`, no reference used) with its mean NIS.

gtsam's example is run through its own ``loadKittiData`` / ``optimize`` with the settings of its
``main()`` (GPS factor every 10th fix, states at every fix), except the first pose's rotation
prior: its ``main()`` gives it precision 0, which makes iSAM2 throw an indeterminate-system error
at x21 with gtsam 4.3.0 (the wheel's own example fails as shipped); here the precision is 1e-2
(a 10 rad sigma: the rotation is still free). Its stdout (it prints every factor) goes to
/dev/null, and that printing is inside its ms per state.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gtsam
import gtsam.examples.IMUKittiExampleGPS as gtsam_example
import numpy as np
from bench_json import write_results
from gtsam.symbol_shorthand import X
from rich.console import Console
from rich.table import Table

from slam_app.datasets.gps_table import read_gps_table
from slam_app.datasets.kitti_raw import T_camrect_imu, imu_clock_offset, read_imu_noise, read_imu_table
from slam_app.evaluation import ate, rpe
from slam_app.graph.gps_ins import GpsInsSettings, calibrate_bias_walk, gps_ins
from slam_app.lidar.genz_binding import quiet_stdout
from slam_app.trajectory import Trajectory, read_kitti_poses

REPO = Path(__file__).resolve().parents[1]
DATA = (REPO.parent / "shared" / "data" / "kitti00_imu_gps_gt").resolve()


def reference_imu_poses() -> Trajectory:
    """The official GT as IMU poses on the IMU clock."""
    T_cam_imu = T_camrect_imu(DATA / "calib_2011_10_03_imu_velo_cam.txt", DATA / "calib_odometry_seq00.txt")
    stamps = np.loadtxt(DATA / "KITTI_00_gt_times.txt") + imu_clock_offset(DATA / "calib_2011_10_03_imu_velo_cam.txt")
    return Trajectory(stamps, read_kitti_poses(DATA / "KITTI_00_gt.txt") @ T_cam_imu)


def scores(estimate: Trajectory, reference: Trajectory) -> dict:
    inside = (estimate.stamps >= reference.stamps[0]) & (estimate.stamps <= reference.stamps[-1])
    estimate = Trajectory(estimate.stamps[inside], estimate.poses[inside])
    truth = reference.interpolated(estimate.stamps)
    result = ate(estimate, truth, "se3", max_diff=1e-6)
    rotation = rpe(estimate, truth, delta=1, max_diff=1e-6)["rotation_deg"]
    return {"ate_rmse_m": result.stats.rmse, "ate_max_m": result.stats.max, "rpe_rot_rmse_deg": rotation["rmse"],
            "rpe_rot_median_deg": rotation["median"], "states": int(len(estimate))}


def run_gtsam_example(gps_skip: int) -> tuple[Trajectory, float]:
    Diagonal = gtsam.noiseModel.Diagonal
    with quiet_stdout():
        calibration, imu, gps = gtsam_example.loadKittiData(
            str(DATA / "KittiEquivBiasedImu.txt"), str(DATA / "KittiGps_converted.txt"),
            str(DATA / "KittiEquivBiasedImu_metadata.txt"))
        t0 = time.perf_counter()
        isam = gtsam_example.optimize(
            gps, imu, sigma_init_x=Diagonal.Precisions(np.array([1e-2] * 3 + [1.0] * 3)),
            sigma_init_v=Diagonal.Sigmas(np.full(3, 1000.0)),
            sigma_init_b=Diagonal.Sigmas(np.array([0.1] * 3 + [5e-5] * 3)),
            noise_model_gps=Diagonal.Precisions(np.array([0.0] * 3 + [1 / 0.07] * 3)), kitti_calibration=calibration,
            first_gps_pose=1, gps_skip=gps_skip)
        seconds = time.perf_counter() - t0
    estimate = isam.calculateEstimate()
    keys = range(1, len(gps))
    trajectory = Trajectory(np.array([gps[i].time for i in keys]),
                            np.stack([estimate.atPose3(X(i)).matrix() for i in keys]))
    return trajectory, 1000.0 * seconds / len(keys)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    reference = reference_imu_poses()
    imu = read_imu_table(DATA / "KittiEquivBiasedImu.txt")
    noise = read_imu_noise(DATA / "KittiEquivBiasedImu_metadata.txt")
    fixes = read_gps_table(DATA / "KittiGps_converted.txt")
    rows: dict[str, dict] = {}

    gps_alone = Trajectory(fixes.stamps, np.tile(np.eye(4), (len(fixes), 1, 1)))
    gps_alone.poses[:, :3, 3] = fixes.positions
    rows["GPS fixes alone"] = {**scores(gps_alone, reference), "ms_per_state": 0.0}
    rows["GPS fixes alone"]["rpe_rot_rmse_deg"] = None  # (no attitude)
    gtsam_trajectory, gtsam_ms = run_gtsam_example(gps_skip=10)
    rows["gtsam IMUKittiExampleGPS, every 10th fix"] = {**scores(gtsam_trajectory, reference), "ms_per_state": gtsam_ms}
    for every in (10, 1):
        settings = GpsInsSettings(fix_every=every)
        t0 = time.perf_counter()
        calibration, result = calibrate_bias_walk(imu, fixes, noise, settings)
        calibration_s = time.perf_counter() - t0
        trajectory = Trajectory(result.stamps, result.T_world_imu)
        label = "every fix" if every == 1 else f"every {every}th fix"
        rows[f"ours, {label}"] = {**scores(trajectory, reference), "ms_per_state": result.ms_per_state,
                                  "gated": len(result.gated), "bias_walk_factor": calibration.factor,
                                  "mean_nis": calibration.mean_nis[calibration.factor],
                                  "mean_nis_tried": {str(k): v for k, v in calibration.mean_nis.items()},
                                  "calibration_s": calibration_s, "summary": result.summary()}
        sheet = gps_ins(imu, fixes, noise, settings)
        rows[f"ours, {label}, data-sheet bias walk"] = {
            **scores(Trajectory(sheet.stamps, sheet.T_world_imu), reference), "ms_per_state": sheet.ms_per_state,
            "gated": len(sheet.gated), "bias_walk_factor": 1.0, "mean_nis": sheet.mean_clipped_nis(21.1)}

    table = Table(title="KITTI 00 GPS-INS (IMU + GPS, no lidar), 470 s; against the official GT (SE3)")
    for column in ("run", "ATE rmse m", "ATE max m", "RPE rot deg (1 s)", "states", "ms / state", "gated",
                   "bias walk x", "mean NIS"):
        table.add_column(column)
    for name, row in rows.items():
        rotation = "-" if row["rpe_rot_rmse_deg"] is None else f"{row['rpe_rot_rmse_deg']:.3f}"
        table.add_row(name, f"{row['ate_rmse_m']:.3f}", f"{row['ate_max_m']:.2f}", rotation,
                      str(row["states"]), f"{row['ms_per_state']:.2f}", str(row.get("gated", "")),
                      f"{row['bias_walk_factor']:g}" if "bias_walk_factor" in row else "",
                      f"{row['mean_nis']:.2f}" if "mean_nis" in row else "")
    console = Console(width=160)
    console.print(table)
    ours = rows["ours, every 10th fix"]["ate_rmse_m"] / rows["gtsam IMUKittiExampleGPS, every 10th fix"]["ate_rmse_m"]
    console.print(f"ours / gtsam's example, every 10th fix: {ours:.3f}x ATE")
    out = write_results(args.out, "kitti00_fusion", {"gps_ins": rows, "ours_over_gtsam_every_10th": ours})
    console.print(f"wrote {out}")


if __name__ == "__main__":
    main()
