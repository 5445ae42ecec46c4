"""Deskewing KITTI scans with per-point times from azimuth (``lidar.sweep_times``): which sweep
model, against which reference.

kitti_hdl64_101 (KITTI 00 frames 0-100, no per-point times) mapped with defaults, then with
times from azimuth under each sweep model: the turning direction, where the sweep starts and
where the scan stamp lies in it. Each run is scored against the bundle's own ``poses.txt``
(a second estimate of the drive, see ../shared/data/README.md) and against the official KITTI 00
poses (``kitti00_imu_gps_gt/KITTI_00_gt.txt``, frames 17-100: its first 17 are interpolated
inside the IMU gap). Prints a table, writes JSON.

    python bench/sweep_times.py [--out bench/results]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from bench_json import write_results
from rich.console import Console
from rich.table import Table

from slam_app.config import load_config
from slam_app.datasets import open_dataset
from slam_app.datasets.kitti_calib import load_ground_truth
from slam_app.evaluation import ate
from slam_app.pipelines.lidar import run_mapping
from slam_app.session import RunDirectory
from slam_app.trajectory import Trajectory, read_tum

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
OFFICIAL_FROM = 17  # the official poses before frame 17 are interpolated at constant speed
MODELS = {  # name: (direction, start azimuth deg, stamp fraction)
    "kiss-icp's KITTI model: clockwise from behind, stamp facing forward": ("cw", 180.0, 0.5),
    "counter-clockwise from behind, stamp facing forward": ("ccw", 180.0, 0.5),
    "the files' point order: counter-clockwise from forward, stamp at the start": ("ccw", 0.0, 0.0),
    "clockwise from forward, stamp at the start": ("cw", 0.0, 0.0),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    recording = DATA / "kitti_hdl64_101"
    variants = {"no per-point times (default)": None, **MODELS}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        official_file = Path(tmp) / "KITTI_00_gt_0-100.txt"
        lines = (DATA / "kitti00_imu_gps_gt" / "KITTI_00_gt.txt").read_text().splitlines()[:101]
        official_file.write_text("\n".join(lines) + "\n")
        for n, (name, model) in enumerate(variants.items()):
            config = load_config()
            if model is not None:
                sweep = config.lidar.sweep_times
                sweep.enabled = True
                sweep.direction, sweep.start_azimuth_deg, sweep.stamp_fraction = model
            run = RunDirectory.create(Path(tmp) / f"run{n}")
            metrics = run_mapping(open_dataset(recording, config.dataset), config, run)
            estimate = read_tum(run.path / "trajectory_tum.txt")
            official, _ = load_ground_truth(official_file, estimate.stamps, recording / "calib.txt")
            tail = slice(OFFICIAL_FROM, None)
            official_ate = ate(Trajectory(estimate.stamps[tail], estimate.poses[tail]),
                               Trajectory(official.stamps[tail], official.poses[tail])).stats.rmse
            rows.append({"model": name, "sweep": model, "deskewed_scans": metrics["frames"]["deskewed"],
                         "ate_vs_poses_txt_m": metrics["evaluation"]["ate"]["rmse"],
                         "ate_vs_official_17_100_m": official_ate, "scans_per_s": metrics.get("scans_per_s")})
    table = Table(title="kitti_hdl64_101: per-point times from azimuth (SE3 ATE)")
    for column in ("sweep model", "deskewed scans", "vs poses.txt", "vs official 00, frames 17-100"):
        table.add_column(column)
    for row in rows:
        table.add_row(row["model"], str(row["deskewed_scans"]), f"{row['ate_vs_poses_txt_m']:.4f} m",
                      f"{row['ate_vs_official_17_100_m']:.4f} m")
    Console().print(table)
    out = write_results(args.out, "sweep_times", {"recording": str(recording), "rows": rows})
    Console().print(f"wrote {out}")


if __name__ == "__main__":
    main()
