"""Every pipeline on every data set of ../shared/data that fits it, in one run, beside the
plain kiss-icp baseline: ATE, RPE, scans/s, peak RSS, loops. Writes
bench/results/<date>.json and .md and prints the table.

    python bench/run_all.py [--quick] [--datasets kitti_hdl64_101 livox_avia_hku_loop pose_graphs]
                            [--pipelines plain-kiss kiss kiss+loops loam hybrid pgo vio] [--max-scans N]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"

LIDAR_SETS = {
    "kitti_hdl64_101": {"preset": None, "gt": None},
    "livox_avia_hku_loop": {"preset": "livox", "gt": "optimized_poses.txt"},
}
PIPELINES = ("plain-kiss", "kiss", "kiss+loops", "loam", "hybrid", "pgo", "vio")
LIDAR_PIPELINES = ("plain-kiss", "kiss", "kiss+loops", "loam", "hybrid")
QUICK_GRAPHS = ["tinyGrid3D", "smallGrid3D", "parking-garage", "sphere2500", "kitti_00"]
ALL_GRAPHS = QUICK_GRAPHS + ["torus3D", "cubicle"]


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _lidar_job(args: tuple[str, str, str, int | None]) -> dict:
    """One pipeline on one data set (its first ``max_scans`` scans, None: all), in a fresh
    process (so that peak RSS is its own)."""
    name, pipeline, workdir, max_scans = args
    import numpy as np

    from slam_app.config import DatasetConfig, load_config
    from slam_app.datasets import open_dataset
    from slam_app.evaluation import evaluate
    from slam_app.trajectory import Trajectory

    spec = LIDAR_SETS[name]
    folder = DATA / name
    dataset_config = DatasetConfig(gt_path=str(folder / spec["gt"]) if spec["gt"] else None)
    dataset = open_dataset(folder, dataset_config)
    scans = dataset.lidar_count() if max_scans is None else min(max_scans, dataset.lidar_count())
    row = {"dataset": name, "pipeline": pipeline, "scans": scans}
    start = time.perf_counter()
    if pipeline == "plain-kiss":
        from kiss_icp.config import load_config as kiss_load_config
        from kiss_icp.kiss_icp import KissICP

        from slam_app.datasets.pointcloud_io import read_cloud

        odometry = KissICP(kiss_load_config(None))
        poses = []
        for path in dataset.files[:scans]:
            odometry.register_frame(read_cloud(path).points, np.empty(0))
            poses.append(odometry.last_pose.copy())
        elapsed = time.perf_counter() - start
        trajectory = Trajectory(np.asarray(dataset.stamps[:scans]), np.stack(poses))
        row["scans_per_s"] = len(poses) / elapsed
        row["loops_accepted"] = None
    else:
        from slam_app.pipelines.lidar import run_mapping
        from slam_app.session import RunDirectory, load_run

        config = load_config(preset=spec["preset"])
        config.dataset = dataset_config
        config.loop.enabled = pipeline == "kiss+loops"
        # the odometry each row names (a preset may choose another one): hybrid in the preset's order
        config.lidar.odometry = pipeline if pipeline in ("loam", "hybrid") else "kiss"
        run = RunDirectory.create(Path(workdir) / f"{name}_{pipeline}")
        metrics = run_mapping(dataset, config, run, max_frames=max_scans)
        trajectory = load_run(run.path).trajectory
        row["scans_per_s"] = metrics["scans_per_s"]
        row["loops_accepted"] = metrics.get("loops", {}).get("accepted")
        row["loops_candidates"] = metrics.get("loops", {}).get("candidates")
    row["wall_s"] = time.perf_counter() - start
    result = evaluate(trajectory, dataset.ground_truth, max_diff=0.05)
    row["ate_rmse_m"] = result["ate"]["rmse"]
    row["rpe_rmse_m"] = result["rpe"]["translation_m"]["rmse"]
    row["peak_rss_mb"] = _peak_rss_mb()
    return row


def _pgo_job(args: tuple[str, str]) -> dict:
    name, workdir = args
    from slam_app.graph.optimize import optimize_g2o

    result = optimize_g2o(DATA / "pose_graphs" / f"{name}.g2o", Path(workdir) / f"{name}.g2o")
    return {"dataset": f"pose_graphs/{name}", "pipeline": "pgo", "poses": result.vertices,
            "initial_error": result.initial_error, "final_error": result.final_error,
            "wall_s": result.seconds, "peak_rss_mb": _peak_rss_mb()}


def _stereo_vio_rows() -> list[dict]:
    """Stereo VO and VIO on gtsam's real KITTI 00 tracks (bench/vio_kitti_stereo.py, its JSON)."""
    import subprocess
    import sys

    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        subprocess.run([sys.executable, str(Path(__file__).parent / "vio_kitti_stereo.py"), "--out", out],
                       check=True, capture_output=True)
        numbers = json.loads((Path(out) / "vio_kitti_stereo.json").read_text())
    wall = time.perf_counter() - start
    return [{"dataset": "VO_stereo_factors00 + kitti00_imu_gps_gt", "pipeline": name.replace("_", " "),
             "ate_rmse_m": value["ate_rmse_m"], "rpe_rmse_m": None, "scans_per_s": None, "peak_rss_mb": None,
             "loops_accepted": None, "wall_s": wall}
            for name, value in numbers.items() if isinstance(value, dict) and "ate_rmse_m" in value]


def _vio_rows() -> list[dict]:
    """The VIO smoother and its ablations on gtsam's real EuRoC V1_01 tracks (bench/vio_eqvio.py)."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    import gtsam
    import vio_eqvio

    from slam_app.config import DatasetConfig
    from slam_app.datasets import open_dataset
    from slam_app.datasets.tracks import read_eqvio_csv
    from slam_app.evaluation import ate
    from slam_app.vio.estimator import VioOptions

    recording = read_eqvio_csv(Path(gtsam.__file__).parent / "Data" / "eqvio_processed_30s.csv")
    euroc = open_dataset(DATA / "euroc_v101_micro",
                         DatasetConfig(gt_path=str(DATA / "euroc_v101_micro" / "groundtruth_vicon2gt.csv")))
    rows = []
    for name, options in (("vio", VioOptions()), ("vio vision-only", VioOptions(use_imu=False)),
                          ("vio imu-only", VioOptions(use_vision=False))):
        start = time.perf_counter()
        trajectory, _, _ = vio_eqvio.run(recording, euroc.calibration.imu_noise, options)
        result = ate(trajectory, euroc.ground_truth, "se3", max_diff=0.005)
        rows.append({"dataset": "eqvio_processed_30s (EuRoC V1_01)", "pipeline": name, "ate_rmse_m": result.stats.rmse,
                     "rpe_rmse_m": None, "scans_per_s": None, "peak_rss_mb": _peak_rss_mb(), "loops_accepted": None,
                     "wall_s": time.perf_counter() - start})
    return rows


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def markdown(rows: list[dict]) -> str:
    lines = ["| data set | pipeline | ATE rmse m | RPE rmse m | scans/s | peak RSS MB | loops | wall s |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r.get("status") == "not built":
            lines.append(f"| {r['dataset']} | {r['pipeline']} | not built: {r['note']} | | | | | |")
        elif r["pipeline"] == "pgo":
            lines.append(f"| {r['dataset']} | pgo ({r['poses']} poses) | error {r['initial_error']:.6g} -> "
                         f"{r['final_error']:.6g} | | | {r['peak_rss_mb']:.0f} | | {r['wall_s']:.2f} |")
        else:
            loops = "-" if r.get("loops_accepted") is None else f"{r['loops_accepted']}/{r['loops_candidates']}"
            rpe = _fmt(r["rpe_rmse_m"], ".4f")
            lines.append(f"| {r['dataset']} | {r['pipeline']} | {r['ate_rmse_m']:.4f} | {rpe} | "
                         f"{_fmt(r['scans_per_s'], '.1f')} | {r['peak_rss_mb']:.0f} | {loops} | {r['wall_s']:.1f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="skip the slow pose graphs and the KITTI stereo VIO (under 5 minutes)")
    parser.add_argument("--datasets", nargs="*", default=[*LIDAR_SETS, "pose_graphs"])
    parser.add_argument("--pipelines", nargs="*", default=list(PIPELINES))
    parser.add_argument("--max-scans", type=int, help="map only the first N scans of each lidar data set")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    started = time.perf_counter()
    rows: list[dict] = []
    context = mp.get_context("spawn")
    with tempfile.TemporaryDirectory() as tmp, context.Pool(1, maxtasksperchild=1) as pool:
        for name in args.datasets:
            if name in LIDAR_SETS:
                for pipeline in LIDAR_PIPELINES:
                    if pipeline in args.pipelines:
                        rows.append(pool.apply(_lidar_job, ((name, pipeline, tmp, args.max_scans),)))
                        print(f"{name} {pipeline}: done", flush=True)
            elif name == "pose_graphs" and "pgo" in args.pipelines:
                for graph in QUICK_GRAPHS if args.quick else ALL_GRAPHS:
                    rows.append(pool.apply(_pgo_job, ((graph, tmp),)))
    if "vio" in args.pipelines:
        rows.extend(_vio_rows())
        if not args.quick:  # about 2.5 min: VO over all 135 frames twice, then VIO
            rows.extend(_stereo_vio_rows())
    table = markdown(rows)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S")
    (args.out / f"{stamp}.json").write_text(json.dumps({"quick": args.quick, "max_scans": args.max_scans, "rows": rows,
                                                        "wall_s": time.perf_counter() - started}, indent=2))
    (args.out / f"{stamp}.md").write_text(table)
    print(f"wrote {args.out / stamp}.json and .md ({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
