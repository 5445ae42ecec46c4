"""Lidar-inertial on the simulated sequence (exact ground truth): lidar only, + IMU factors in
the pose graph, + gyro rotation seeding KISS-ICP, both, with loop closure off so that only the IMU
differs; then lidar only and both with loop closure on (the default mapping). Prints a table,
writes JSON.

    python bench/lidar_inertial_sim.py [--duration 95] [--out bench/results]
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
from slam_app.pipelines.lidar import run_mapping
from slam_app.session import RunDirectory
from slam_app.sim.sequence import SimConfig, cached_sequence

REPO = Path(__file__).resolve().parents[1]
VARIANTS = {"lidar only": (False, False, False), "+ IMU factors": (True, False, False),
            "+ IMU rotation seed": (False, True, False), "+ both": (True, True, False),
            "loops on, lidar only": (False, False, True), "loops on, + IMU factors": (True, False, True),
            "loops on, + both": (True, True, True)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    parser.add_argument("--duration", type=float, default=SimConfig().duration_s, help="s of simulated drive")
    args = parser.parse_args()
    sequence = cached_sequence(SimConfig(duration_s=args.duration))
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, (factors, seed, loops) in VARIANTS.items():
            config = load_config()
            config.loop.enabled = loops
            config.graph.imu_factors, config.lidar.imu_prediction = factors, seed
            folder = Path(tmp) / "".join(c if c.isalnum() else "_" for c in name)
            metrics = run_mapping(open_dataset(sequence, config.dataset), config, RunDirectory.create(folder))
            results[name] = {"ate_rmse_m": metrics["evaluation"]["ate"]["rmse"],
                             "imu_factors": metrics["graph"].get("imu_factors", 0),
                             "solver_failures": len(metrics["graph"]["solver_failures"]),
                             "loops_accepted": metrics["loops"]["accepted"],
                             "scans_per_s": metrics["scans_per_s"]}
    table = Table(title=f"simulated sequence {sequence.name} ({args.duration:g} s): lidar vs lidar-inertial")
    for column in ("variant", "ATE rmse m", "IMU factors", "loops accepted", "solver failures", "scans/s"):
        table.add_column(column)
    for name, r in results.items():
        table.add_row(name, f"{r['ate_rmse_m']:.4f}", str(r["imu_factors"]), str(r["loops_accepted"]),
                      str(r["solver_failures"]),
                      f"{r['scans_per_s']:.1f}")
    Console().print(table)
    out = write_results(
        args.out, "lidar_inertial_sim", {"sequence": str(sequence), "duration_s": args.duration, "results": results})
    Console().print(f"wrote {out}")


if __name__ == "__main__":
    main()
