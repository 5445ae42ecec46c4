"""Real KITTI 00 fusion (``../shared/data/kitti00_imu_gps_gt``): GPS-INS with no lidar over the
whole drive (470 s, 3.7 km, 100 Hz IMU, 1 Hz GPS) beside gtsam's own IMUKittiExampleGPS run on
the same files, against the official KITTI 00 ground truth; then the lidar (kitti_hdl64_101 =
frames 0-100) with the same drive's IMU over frames 14-100, where the IMU has no gap.

    python bench/kitti00_fusion.py [--out bench/results] [--part gps_ins|lidar|diagnosis|all]

(``--part lidar`` also maps the frames as a bag with no calibration: ``bag_rows``.)

Lidar rows (``examples/kitti00_lidar_imu_gps.yaml``, ``slam-app map`` defaults, ``--start 14``,
the settings of ``LIDAR_RUNS`` over them; SE3 ATE and RPE over one frame against the official GT
in the lidar frame): lidar only, with no deskewing (KITTI's files have no point times) and with
the odometry's constant-velocity deskewing (times from azimuth, as the kitti preset); + IMU
deskewing (the gyro's rotation within each sweep); + IMU factors (``graph.with_imu.gravity_window_s:
5``: 8.6 s of IMU is less than the default 10 s window), their noise measured by the run itself
(the gyro's white noise and clock offset against the window's lidar rotations, the bias walks by
GPS-INS over the drive's IMU and GPS; no reference used); + GPS factors in the final batch; and
the IMU factors with the data sheet's noise (the default before), for the reason. Each IMU row is
checked against the lidar-only run with the same deskewing.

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
import sys
import tempfile
import time
from pathlib import Path

import gtsam
import gtsam.examples.IMUKittiExampleGPS as gtsam_example
import numpy as np
import yaml
from bench_json import write_results
from gtsam.symbol_shorthand import X
from rich.console import Console
from rich.table import Table

from slam_app.config import load_config
from slam_app.datasets import open_dataset
from slam_app.datasets.kitti_raw import imu_clock_offset
from slam_app.evaluation import evaluate_interpolated
from slam_app.graph.gps_ins import GpsInsSettings, calibrate_bias_walk, gps_ins
from slam_app.lidar.genz_binding import quiet_stdout
from slam_app.pipelines.plan import create_run, plan_mapping, run_plan
from slam_app.trajectory import Trajectory, read_tum

REPO = Path(__file__).resolve().parents[1]
DATA = (REPO.parent / "shared" / "data" / "kitti00_imu_gps_gt").resolve()


def scores(estimate: Trajectory, reference: Trajectory) -> dict:
    result = evaluate_interpolated(estimate, reference)
    rotation = result["rpe"]["rotation_deg"]
    return {"ate_rmse_m": result["ate"]["rmse"], "ate_max_m": result["ate"]["max"],
            "rpe_rot_rmse_deg": rotation["rmse"], "rpe_rot_median_deg": rotation["median"],
            "states": int(result["ate"]["pairs"])}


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


def manifest_with(folder: Path, name: str = "kitti00_lidar_imu_gps.yaml") -> Path:
    """A shipped manifest of ``examples/`` with absolute paths (derived at bench time, in
    ``folder``); ``gtsam_data:`` paths stay as they are."""
    source = REPO / "examples" / name
    data = yaml.safe_load(source.read_text())
    for section in ("lidar", "imu", "gps", "camera", "ground_truth"):
        for key in ("path", "stamps", "noise_file", "calibration"):
            if key in data.get(section, {}) and not data[section][key].startswith("gtsam_data:"):
                data[section][key] = str((source.parent / data[section][key]).resolve())
    path = folder / name
    path.write_text(yaml.safe_dump(data))
    return path


def map_lidar(manifest: Path, out: Path, settings: dict | None = None) -> dict:
    """``slam-app map MANIFEST --start 14`` (with ``settings``) through the library; metrics.json."""
    config = load_config(settings=settings)
    dataset = open_dataset(manifest, config.dataset)
    plan = plan_mapping(dataset, config, start=14)
    run = create_run(manifest, out, plan, start=14)
    return run_plan(plan, dataset, run, start=14)


# (run, settings over the defaults, the lidar-only run it is checked against or None)
_NO_IMU, _NO_GPS = {"graph.imu_factors": False}, {"graph.gps_factors": False}
_WINDOW = {"graph.with_imu.gravity_window_s": 5.0}  # 8.6 s of IMU is less than the default 10 s window
_SWEEP = {"lidar.sweep_times.enabled": True}  # the kitti preset's per-point times from azimuth
LIDAR_RUNS = [
    ("lidar only", {**_NO_IMU, **_NO_GPS, "lidar.imu_deskew": False}, None),
    ("lidar only, constant-velocity deskewing", {**_NO_IMU, **_NO_GPS, **_SWEEP, "lidar.imu_deskew": False}, None),
    ("+ IMU deskewing", {**_NO_IMU, **_NO_GPS, **_SWEEP}, "lidar only, constant-velocity deskewing"),
    ("+ IMU factors", {**_WINDOW, **_NO_GPS}, "lidar only"),
    ("+ IMU deskewing + IMU factors", {**_WINDOW, **_NO_GPS, **_SWEEP}, "lidar only, constant-velocity deskewing"),
    ("+ IMU factors + GPS factors", _WINDOW, "lidar only"),
    ("+ IMU deskewing + IMU factors + GPS factors", {**_WINDOW, **_SWEEP}, "lidar only, constant-velocity deskewing"),
    ("lidar + GPS factors (no IMU)", _NO_IMU, None),
    ("+ IMU factors, data-sheet noise and the README's offset (the earlier default)",
     {**_WINDOW, **_NO_GPS, "graph.with_imu.measure_gyro": False, "graph.with_imu.bias_walk_from_gps": False}, None),
]


def lidar_rows(console: Console) -> dict:
    rows: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        manifest = manifest_with(folder)
        metrics = {name: map_lidar(manifest, folder / f"run{i}", settings)
                   for i, (name, settings, _) in enumerate(LIDAR_RUNS)}
    alignment = metrics["lidar only"]["lidar_imu_alignment"]
    for name, m in metrics.items():
        evaluation = m["evaluation"]
        graph = m.get("graph", {})
        rows[name] = {"ate_rmse_m": evaluation["ate"]["rmse"],
                      "rpe_trans_rmse_m": evaluation["rpe"]["translation_m"]["rmse"],
                      "rpe_rot_rmse_deg": evaluation["rpe"]["rotation_deg"]["rmse"],
                      "imu_factors": graph.get("imu_factors", 0), "gps": graph.get("gps"),
                      "deskewed": m["frames"]["deskewed"], "imu_deskewed": m["odometry"].get("imu_deskewed", 0),
                      "scans": m["frames"]["registered"], "scans_per_s": m["scans_per_s"],
                      "imu_noise": m.get("imu_noise"), "gyro_calibration": graph.get("imu", {}).get("gyro_calibration")}
    table = Table(title="KITTI 00 frames 14-100, lidar (+ IMU, + GPS); official GT in the lidar frame (SE3)")
    for column in ("run", "ATE rmse m", "RPE trans m (1 frame)", "RPE rot deg (1 frame)", "deskewed (IMU)",
                   "IMU factors", "GPS factors", "scans/s"):
        table.add_column(column)
    for name, row in rows.items():
        gps = "" if row["gps"] is None else f"{row['gps'].get('factors', 0)} ({row['gps'].get('gated', 0)} gated)"
        table.add_row(name, f"{row['ate_rmse_m']:.4f}", f"{row['rpe_trans_rmse_m']:.4f}",
                      f"{row['rpe_rot_rmse_deg']:.4f}", f"{row['deskewed']} ({row['imu_deskewed']})",
                      str(row["imu_factors"]), gps, f"{row['scans_per_s']:.1f}")
    console.print(table)
    console.print(f"lidar-IMU clock offset against the whole span's lidar odometry: "
                  f"{1e3 * alignment['clock_offset_s']:+.1f} ms (on top of the README's 0.51 s; the visual gyro "
                  f"alignment found +21 ms)")
    default = rows["+ IMU factors"]
    gyro, walk = default["gyro_calibration"], default["imu_noise"]
    console.print(f"the IMU factors' noise, measured by the run before it adds them: gyro white noise "
                  f"{gyro['gyro_noise_density_used']:.2e} rad/s/sqrt(Hz) "
                  f"({gyro['gyro_noise_density_used'] / gyro['gyro_noise_density_sheet']:.1f}x the data sheet's; "
                  f"clock offset {1e3 * gyro['clock_offset_s']:+.1f} ms over its {gyro['keyframes']} window "
                  f"keyframes, {'applied' if gyro['clock_offset_applied'] else 'not applied'}), bias walks "
                  f"x{walk['bias_walk_factor']:g} (GPS-INS over the drive)")
    # the checks, kept whether or not they hold (a failing one is a finding): each IMU
    # row against the lidar-only run with the same deskewing
    checks = {"offset within 10 ms of the visual 21 ms": abs(alignment["clock_offset_s"] - 0.021) <= 0.010}
    for name, _, baseline in LIDAR_RUNS:
        if baseline is None:
            continue
        row, lidar = rows[name], rows[baseline]
        checks[f"{name}: ATE within 5 % of {baseline}"] = row["ate_rmse_m"] <= 1.05 * lidar["ate_rmse_m"]
        checks[f"{name}: RPE rotation below {baseline}"] = row["rpe_rot_rmse_deg"] < lidar["rpe_rot_rmse_deg"]
    checks = {name: bool(ok) for name, ok in checks.items()}
    for name, ok in checks.items():
        console.print(f"{'PASS' if ok else 'FAIL'}  {name}", highlight=False)
    return {"runs": rows, "lidar_imu_alignment": alignment, "checks": checks}


def bag_rows(console: Console) -> dict:
    """The same frames 14-100 as a bag with no calibration: the real scans (every 3rd point, to
    keep the bag small) and the real IMU turned by a known 20 deg mount, written at bench time.
    The run estimates the IMU's rotation to the lidar (against the calibration's times the mount)
    and its clock; ATE against the lidar alone from the same bag."""
    from scipy.spatial.transform import Rotation

    sys.path.insert(0, str(REPO))
    from slam_app.types import ImuBatch, LidarScan
    from tests.helpers import write_bag

    runs = {"bag, lidar only": {"graph.imu_factors": False},
            "bag, IMU with no calibration": {"graph.with_imu.gravity_window_s": 5.0}}
    rows: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        drive = open_dataset(manifest_with(folder))
        R_mount = Rotation.from_rotvec(np.radians(20.0) * np.array([0.0, 0.6, 0.8])).as_matrix()
        inside = (drive.imu.stamps > 1.0) & (drive.imu.stamps < 10.5)
        imu = ImuBatch(drive.imu.stamps[inside], drive.imu.gyro[inside] @ R_mount.T,
                       drive.imu.accel[inside] @ R_mount.T)
        scans = [(s.stamp, s.points[::3], None) for s in drive.stream(14) if isinstance(s, LidarScan)]
        bag = write_bag(folder / "kitti00.bag", "ros1", scans, imu=imu)
        for i, (name, settings) in enumerate(runs.items()):
            config = load_config(settings=settings)
            dataset = open_dataset(bag, config.dataset)
            plan = plan_mapping(dataset, config)
            metrics = run_plan(plan, dataset, create_run(bag, folder / f"run{i}", plan))
            evaluation = evaluate_interpolated(read_tum(folder / f"run{i}" / "trajectory_tum.txt"), drive.ground_truth)
            graph = metrics["graph"]
            rows[name] = {"ate_rmse_m": evaluation["ate"]["rmse"], "imu_factors": graph.get("imu_factors", 0),
                          "gyro_calibration": graph.get("imu", {}).get("gyro_calibration")}
    found = rows["bag, IMU with no calibration"]["gyro_calibration"]
    R_true = R_mount @ drive.calibration.T_base_lidar[:3, :3]  # R_imu'_lidar (the IMU is the base)
    estimated = np.array(found["R_imu_lidar"])
    up = np.array([0.0, 0.0, 1.0])
    rotation = {"error_deg": float(np.degrees(Rotation.from_matrix(estimated @ R_true.T).magnitude())),
                "vertical_error_deg": float(np.degrees(np.arccos(np.clip((estimated @ up) @ (R_true @ up), -1, 1))))}
    alone, fused = rows["bag, lidar only"]["ate_rmse_m"], rows["bag, IMU with no calibration"]["ate_rmse_m"]
    console.print(f"bag with no calibration (IMU mounted 20 deg off): ATE lidar only {alone:.4f} m, with the IMU "
                  f"{fused:.4f} m ({fused / alone:.3f}x); rotation estimated {rotation['error_deg']:.2f} deg off "
                  f"(vertical {rotation['vertical_error_deg']:.2f}); clock offset {1e3 * found['clock_offset_s']:+.1f} "
                  f"ms, sigma {1e3 * found['clock_offset_sigma_s']:.1f} ms, "
                  f"{'applied' if found['clock_offset_applied'] else 'not applied'}")
    return {**rows, "rotation": rotation, "ratio": fused / alone}


def accelerometer_noise(odometry: Trajectory, imu, T_lidar_imu: np.ndarray,
                        spans: tuple[int, ...] = (2, 4, 8)) -> dict:
    """The accelerometer's effective white noise against the lidar odometry, with no reference:
    for poses (i, i + m, i + 2m) the IMU position's second difference against the specific force
    double integrated over the same span (gtsam preintegration, the rotations from the lidar,
    a constant bias and gravity fitted by least squares). The residual's variance per axis is
    ``sigma_a^2 h^2 (h1 + h2) / 3`` from the accelerometer plus a constant share from the lidar's
    position noise; fitted over the spans (0.2-0.8 s), nonnegative."""
    from scipy.optimize import nnls

    from slam_app.imu.preintegration import GRAVITY, preintegrate

    T = odometry.poses @ T_lidar_imu
    t = odometry.stamps
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(GRAVITY)

    def residual(i0: int, i1: int, i2: int, bias: np.ndarray) -> tuple[np.ndarray, float]:
        h1, h2 = t[i1] - t[i0], t[i2] - t[i1]
        b = gtsam.imuBias.ConstantBias(bias, np.zeros(3))
        first, second = preintegrate(imu, t[i0], t[i1], b, params), preintegrate(imu, t[i1], t[i2], b, params)
        v0 = (T[i1, :3, 3] - T[i0, :3, 3] - T[i0, :3, :3] @ first.deltaPij()) / h1
        v1 = v0 + T[i0, :3, :3] @ first.deltaVij()
        predicted = T[i1, :3, 3] + v1 * h2 + T[i1, :3, :3] @ second.deltaPij()
        return T[i2, :3, 3] - predicted, (h1 / 2) * h2 + h2**2 / 2  # (gravity's coefficient)

    triples = [(m, i, i + m, i + 2 * m) for m in spans for i in range(len(t) - 2 * m)]
    base = [residual(a, b, c, np.zeros(3)) for _, a, b, c in triples]
    r0 = np.array([r for r, _ in base])
    gravity_coefficient = np.array([c for _, c in base])
    J = np.stack([np.array([residual(a, b, c, e)[0] for _, a, b, c in triples]) - r0 for e in np.eye(3)], axis=2)
    A = np.concatenate([-gravity_coefficient[:, None, None] * np.eye(3)[None], J], axis=2).reshape(-1, 6)
    x = np.linalg.lstsq(A, -r0.reshape(-1), rcond=None)[0]
    left = (r0.reshape(-1) + A @ x).reshape(-1, 3)
    span_of = np.array([m for m, *_ in triples])
    h = np.array([t[b] - t[a] for _, a, b, _ in triples])
    design, variance = [], []
    for m in spans:
        rows = span_of == m
        design.append([np.mean(h[rows] ** 2 * (2 * h[rows]) / 3), 1.0])
        variance.append(float(np.median(left[rows] ** 2) / 0.455))  # robust, per axis
    (accel, lidar), _ = nnls(np.array(design), np.array(variance))
    return {"accel_noise_density": float(np.sqrt(accel)), "lidar_residual_m": float(np.sqrt(lidar)),
            "residual_rms_m_per_span": {str(m): float(np.sqrt(v)) for m, v in zip(spans, variance)}}


def diagnosis_rows(console: Console) -> dict:
    """Why the IMU factors cost ATE here: the accelerometer's white noise measured against the
    lidar odometry; the IMU deskewing + IMU factors run with other windows, weights and gyro
    noise; and the factors' chi-square per degree of freedom after the final batch."""
    from slam_app.datasets.kitti_raw import read_imu_noise
    from slam_app.graph.pose_graph import between_factor
    from slam_app.pipelines.lidar import lidar_imu_link, run_mapping
    from slam_app.session import RunDirectory

    sweep = {"lidar.sweep_times.enabled": True, "graph.gps_factors": False}
    variants = {"constant-velocity deskewing, lidar only": {**sweep, "graph.imu_factors": False,
                                                            "lidar.imu_deskew": False},
                "IMU deskewing + IMU factors, window 5 s (the bench's)": {
                    **sweep, "graph.with_imu.gravity_window_s": 5.0},
                "the same, window 4 s": {**sweep, "graph.with_imu.gravity_window_s": 4.0},
                "the same, window 7 s": {**sweep, "graph.with_imu.gravity_window_s": 7.0},
                "the same, odometry edges' points x3": {**sweep, "graph.with_imu.gravity_window_s": 5.0,
                                                        "graph.with_imu.odometry_effective_points": 3000.0},
                "the same, the data sheet's gyro": {**sweep, "graph.with_imu.gravity_window_s": 5.0,
                                                    "graph.with_imu.measure_gyro": False}}
    rows: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        manifest = manifest_with(folder)
        for i, (name, settings) in enumerate(variants.items()):
            config = load_config(settings=settings)
            dataset = open_dataset(manifest, config.dataset)
            held = {}
            metrics = run_mapping(dataset, config, RunDirectory.create(folder / f"run{i}"), start=14,
                                  on_update=lambda slam, held=held: held.__setitem__("slam", slam))
            row = {"ate_rmse_m": metrics["evaluation"]["ate"]["rmse"],
                   "rpe_rot_rmse_deg": metrics["evaluation"]["rpe"]["rotation_deg"]["rmse"]}
            graph = held["slam"].backend.graph
            values = graph.values()
            imu = [2.0 * f.error(values) / 15.0 for kind, f in graph.extra_factors if kind == "imu"]
            if imu:
                odometry = [2.0 * between_factor(e).error(values) / 6.0 for e in graph.edges if e.kind == "odometry"]
                row.update(imu_chi2_per_dof=float(np.mean(imu)), odometry_chi2_per_dof=float(np.mean(odometry)))
            rows[name] = row
            if i == 0:
                link = lidar_imu_link(dataset)
                odometry_trajectory = read_tum(folder / "run0" / "trajectory_odometry_tum.txt")
        noise = accelerometer_noise(odometry_trajectory, link.imu, link.T_lidar_imu)
    baseline = rows["constant-velocity deskewing, lidar only"]["ate_rmse_m"]
    table = Table(title="KITTI 00 frames 14-100: why the IMU factors cost ATE (official GT, SE3)")
    for column in ("run", "ATE m", "x lidar only", "RPE rot deg", "IMU chi2/dof", "odometry chi2/dof"):
        table.add_column(column)
    for name, row in rows.items():
        table.add_row(name, f"{row['ate_rmse_m']:.4f}", f"{row['ate_rmse_m'] / baseline:.3f}",
                      f"{row['rpe_rot_rmse_deg']:.4f}", f"{row.get('imu_chi2_per_dof', float('nan')):.3f}",
                      f"{row.get('odometry_chi2_per_dof', float('nan')):.3f}")
    console.print(table)
    sheet = read_imu_noise(DATA / "KittiEquivBiasedImu_metadata.txt").accel_noise_density
    console.print(f"accelerometer white noise against the lidar odometry: {noise['accel_noise_density']:.4f} "
                  f"m/s^2/sqrt(Hz) (data sheet {sheet}); the lidar's share of the residual "
                  f"{noise['lidar_residual_m']:.4f} m; residual per span {noise['residual_rms_m_per_span']}")
    return {"runs": rows, "accelerometer": {**noise, "data_sheet": sheet}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    parser.add_argument("--part", choices=("gps_ins", "lidar", "diagnosis", "all"), default="all")
    args = parser.parse_args()
    console = Console(width=160)
    results: dict = {}
    if args.part in ("lidar", "all"):
        results["lidar"] = lidar_rows(console)
        results["bag"] = bag_rows(console)
    if args.part in ("diagnosis", "all"):
        results["diagnosis"] = diagnosis_rows(console)
    if args.part in ("gps_ins", "all"):
        results.update(gps_ins_rows(console))
    out = write_results(args.out, "kitti00_fusion", results)
    console.print(f"wrote {out}")


def gps_ins_rows(console: Console) -> dict:
    """The drive through the shipped manifest (the streams and the reference on KITTI 00's clock)."""
    drive = open_dataset(REPO / "examples" / "kitti00_gps_ins.yaml")
    reference, imu, fixes, noise = drive.ground_truth, drive.imu, drive.gps, drive.calibration.imu_noise
    rows: dict[str, dict] = {}

    gps_alone = Trajectory(fixes.stamps, np.tile(np.eye(4), (len(fixes), 1, 1)))
    gps_alone.poses[:, :3, 3] = fixes.positions
    rows["GPS fixes alone"] = {**scores(gps_alone, reference), "ms_per_state": 0.0}
    rows["GPS fixes alone"]["rpe_rot_rmse_deg"] = None  # (no attitude)
    gtsam_trajectory, gtsam_ms = run_gtsam_example(gps_skip=10)  # (on the IMU clock: moved to the drive's)
    offset = imu_clock_offset(DATA / "calib_2011_10_03_imu_velo_cam.txt")
    gtsam_trajectory = Trajectory(gtsam_trajectory.stamps - offset, gtsam_trajectory.poses)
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
    console.print(table)
    ours = rows["ours, every 10th fix"]["ate_rmse_m"] / rows["gtsam IMUKittiExampleGPS, every 10th fix"]["ate_rmse_m"]
    console.print(f"ours / gtsam's example, every 10th fix: {ours:.3f}x ATE")
    return {"gps_ins": rows, "ours_over_gtsam_every_10th": ours}


if __name__ == "__main__":
    main()
