"""Reading ahead in a forked process against a thread: kitti_hdl64_101 (LAZ) mapped with the
defaults, each reader twice, alternating, in one run; scans/s and the per-scan stage times from
metrics.json (``register``: the odometry, which a reader thread slows while lazrs decodes holding
the GIL).

    python bench/read_ahead.py [--out bench/results]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from bench_json import write_results
from rich.console import Console
from rich.table import Table

import slam_app.pipelines.lidar as lidar_pipeline
from slam_app.config import load_config
from slam_app.datasets import open_dataset
from slam_app.pipelines import prefetch
from slam_app.session import RunDirectory

REPO = Path(__file__).resolve().parents[1]
KITTI = REPO.parent / "shared" / "data" / "kitti_hdl64_101"
READERS = {"process": prefetch.read_ahead_in_process, "thread": prefetch.read_ahead_in_thread}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    runs: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(args.repeats):
            for name, reader in READERS.items():
                lidar_pipeline.read_ahead = reader  # the one name timed_records calls
                config = load_config()
                metrics = lidar_pipeline.run_mapping(open_dataset(KITTI, config.dataset), config,
                                                     RunDirectory.create(Path(tmp) / f"{name}_{repeat}"))
                stages = {stage: round(t["per_scan_ms"], 1) for stage, t in metrics["stages"].items()}
                runs.append({"reader": name, "scans_per_s": metrics["scans_per_s"], "per_scan_ms": stages,
                             "ate_rmse_m": metrics["evaluation"]["ate"]["rmse"]})
    table = Table(title="kitti_hdl64_101, defaults: the reader")
    for column in ("reader", "scans/s", "register ms", "load ms", "ATE m"):
        table.add_column(column)
    for r in runs:
        table.add_row(r["reader"], f"{r['scans_per_s']:.1f}", f"{r['per_scan_ms']['register']:.1f}",
                      f"{r['per_scan_ms']['load']:.1f}", f"{r['ate_rmse_m']:.4f}")
    Console(width=120).print(table)
    out = write_results(args.out, "read_ahead", {"command": "python bench/read_ahead.py", "runs": runs})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
