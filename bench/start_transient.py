"""KISS-ICP's start with and without ``lidar.kiss_start``: how far the first poses are from the
reference, odometry only, no alignment (both start at the first scan's frame).

The simulator's moving start (0.47 m per scan, exact truth, per-point times) and
kitti_hdl64_101 (no point times: only the point-to-plane start applies; its poses.txt as
reference). Prints a table, writes JSON.

    python bench/start_transient.py [--scans 40] [--out bench/results]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from bench_json import write_results
from rich.console import Console
from rich.table import Table

from slam_app.config import load_config
from slam_app.datasets import open_dataset
from slam_app.lidar.kiss import KissOdometry
from slam_app.sim.sequence import SimConfig, cached_sequence
from slam_app.types import LidarScan

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"


def position_errors(path: Path, scans: int, kiss_start: bool) -> np.ndarray:
    """Each of the first ``scans`` odometry positions' distance from the reference (m)."""
    config = load_config()
    if not kiss_start:
        config.lidar.kiss_start.plane_scans = 0
        config.lidar.kiss_start.search_first_motion = False
    dataset = open_dataset(path, config.dataset)
    odometry = KissOdometry(config.lidar)
    records = [r for r in dataset.stream(0, scans) if isinstance(r, LidarScan)]
    poses = [odometry.register(scan).T_world_lidar for scan in records]
    reference = dataset.ground_truth
    truth = [reference.poses[int(np.argmin(np.abs(reference.stamps - scan.stamp)))] for scan in records]
    T0 = np.linalg.inv(truth[0])
    return np.array([np.linalg.norm(T[:3, 3] - (T0 @ G)[:3, 3]) for T, G in zip(poses, truth)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=40)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    recordings = {"simulator (95 s town, start at speed)": cached_sequence(SimConfig(duration_s=95.0)) / "lidar",
                  "kitti_hdl64_101": DATA / "kitti_hdl64_101"}
    table = Table(title="odometry position error over the first scans (m, no alignment)")
    for column in ("recording", "lidar.kiss_start", "worst of the first 10", "10th", f"scan {args.scans - 1}"):
        table.add_column(column)
    rows = []
    for name, path in recordings.items():
        for on in (False, True):
            errors = position_errors(path, args.scans, on)
            rows.append({"recording": name, "kiss_start": on, "first_10_max_m": float(errors[:10].max()),
                         "tenth_m": float(errors[9]), "last_m": float(errors[-1]), "errors_m": errors.tolist()})
            table.add_row(name, "on (default)" if on else "off (kiss-icp's start)", f"{errors[:10].max():.3f}",
                          f"{errors[9]:.3f}", f"{errors[-1]:.3f}")
    Console().print(table)
    out = write_results(args.out, "start_transient", {"scans": args.scans, "rows": rows})
    Console().print(f"wrote {out}")


if __name__ == "__main__":
    main()
