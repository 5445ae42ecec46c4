"""Which of the simulator's sensors ``slam-app demo`` should map with: its sequence (the 95 s
town loop, exact ground truth) mapped with the demo's settings (lidar + stereo camera, IMU left
out) and with the IMU's factors added (``--deskew``: and IMU deskewing, the full defaults; slow on
60,000-point scans). Side by side on one machine: ATE, loops, camera edges, IMU factors, scans/s.

    python bench/demo_sensors.py [--deskew] [--out bench/results]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from bench_json import write_results
from one_graph import map_run
from rich.console import Console
from rich.table import Table

from slam_app.cli import DEMO_SETTINGS
from slam_app.sim.sequence import SimConfig, cached_sequence


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--deskew", action="store_true", help="also the full defaults (IMU deskewing)")
    args = parser.parse_args()
    runs = {"demo (lidar + stereo)": DEMO_SETTINGS,
            "+ IMU factors": {**DEMO_SETTINGS, "graph.imu_factors": True}}
    if args.deskew:
        runs["+ IMU factors and deskewing (defaults)"] = {}
    sequence = cached_sequence(SimConfig())
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, settings) in enumerate(runs.items()):
            metrics = map_run(sequence, Path(tmp) / f"run{i}", settings)
            rows[name] = {"settings": settings, "ate_rmse_m": metrics["evaluation"]["ate"]["rmse"],
                          "loops": metrics["loops"]["accepted"], "edges": metrics["graph"]["edges"],
                          "imu_factors": metrics["graph"].get("imu_factors", 0),
                          "scans_per_s": metrics["scans_per_s"], "wall_s": metrics["wall_time_s"]}
    path = write_results(args.out, "demo_sensors", {"sequence": str(sequence), "runs": rows})
    table = Table(title=f"slam-app demo's sequence {sequence.name}: which sensors")
    for column in ("run", "ATE m", "loops", "edges", "IMU factors", "scans/s", "wall s"):
        table.add_column(column)
    for name, r in rows.items():
        table.add_row(name, f"{r['ate_rmse_m']:.4f}", str(r["loops"]),
                      " ".join(f"{k} {v}" for k, v in r["edges"].items()), str(r["imu_factors"]),
                      f"{r['scans_per_s']:.1f}", f"{r['wall_s']:.0f}")
    Console(width=170).print(table)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
