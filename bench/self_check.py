"""The odometry's self-check on the Livox loop: each backend's odometry alone (no pose graph, the
sensor profile's other settings), with ``lidar.self_check`` on with all four starts, on with the
first two only (no motion, scan to scan) and off: SE3 ATE against optimized_poses.txt,
scans/s of the registration loop, and what the check did.

    python bench/self_check.py [--out bench/results]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from bench_json import write_results
from rich.console import Console
from rich.table import Table

from slam_app.config import DatasetConfig, load_config
from slam_app.datasets import open_dataset
from slam_app.evaluation import ate
from slam_app.lidar.odometry import make_odometry
from slam_app.lidar.self_check import ALL_STARTS, SCAN_STARTS
from slam_app.pipelines.profile import profile_config
from slam_app.trajectory import Trajectory
from slam_app.types import LidarScan

REPO = Path(__file__).resolve().parents[1]
LIVOX = REPO.parent / "shared" / "data" / "livox_avia_hku_loop"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    dataset = open_dataset(LIVOX, DatasetConfig(gt_path=str(LIVOX / "optimized_poses.txt")))
    scans = [item for item in dataset.stream() if isinstance(item, LidarScan)]
    stamps = np.array([scan.stamp for scan in scans])
    variants = {"all starts": {"lidar.self_check.starts": list(ALL_STARTS)},
                "two starts": {"lidar.self_check.starts": list(SCAN_STARTS)},
                "off": {"lidar.self_check.enabled": False}}
    results: dict[str, dict] = {}
    for kind in ("kiss", "genz", "loam"):
        results[kind] = {}
        for variant, settings in variants.items():
            config = profile_config(dataset, load_config(settings={"lidar.odometry": kind, **settings})).config
            odometry = make_odometry(config.lidar)
            start = time.perf_counter()
            poses = np.stack([odometry.register(scan).T_world_lidar for scan in scans])
            rate = len(scans) / (time.perf_counter() - start)
            error = ate(Trajectory(stamps, poses), dataset.ground_truth, max_diff=0.05).stats.rmse
            results[kind][variant] = {"ate_rmse_m": error, "scans_per_s": rate,
                                      "self_check": odometry.summary().get("self_check")}
            print(f"{kind} {variant}: {error:.3f} m, {rate:.1f} scans/s", flush=True)
    table = Table(title="Livox loop, odometry only: the self-check with all its starts / two starts / off")
    for column in ("odometry", *(f"ATE {v}" for v in variants), *(f"scans/s {v}" for v in variants), "checked",
                   "kept (all starts)"):
        table.add_column(column)
    for kind, r in results.items():
        check = r["all starts"]["self_check"]
        table.add_row(kind, *(f"{r[v]['ate_rmse_m']:.3f} m" for v in variants),
                      *(f"{r[v]['scans_per_s']:.1f}" for v in variants), f"{check['checked']} of {len(scans)}",
                      ", ".join(f"{k} {v}" for k, v in check["kept"].items()))
    Console(width=200).print(table)
    out = write_results(args.out, "self_check", {"command": "python bench/self_check.py", "results": results})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
