"""The simulator's solid-state lidar (a Livox-style 70 deg rosette) against its spinning 64-beam
one over the same 95 s route (the demo's), both mapped with `slam-app map` defaults (the sensor
profile chooses): SE3 ATE against the exact truth, odometry-only ATE, loops, scans/s; then the
rosette with each backend (``lidar.odometry`` kiss / genz / loam, the profile's other settings),
the alternatives the profile chose among.

    python bench/sim_solid_state.py [--duration 95] [--out bench/results]

The sequences are simulated once and cached (``~/.cache/slam_app/sim``), as `slam-app demo` does.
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
from slam_app.sim.sensors import LidarModel
from slam_app.sim.sequence import SimConfig, cached_sequence

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=95.0)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    results = {}
    runs = [("spinning 64-beam", LidarModel(), {}), ("rosette 70 deg", LidarModel(pattern="rosette"), {})]
    runs += [(f"rosette 70 deg, {kind}", LidarModel(pattern="rosette"), {"lidar.odometry": kind})
             for kind in ("kiss", "genz", "loam")]
    with tempfile.TemporaryDirectory() as tmp:
        for name, lidar, settings in runs:
            sequence = cached_sequence(SimConfig(duration_s=args.duration, lidar=lidar))
            config = load_config(settings=settings)
            metrics = run_mapping(open_dataset(sequence / "lidar", config.dataset), config,
                                  RunDirectory.create(Path(tmp) / name.replace(" ", "_").replace(",", "")))
            profile = metrics["sensor_profile"]
            results[name] = {"sequence": str(sequence), "settings": settings,
                             "ate_rmse_m": metrics["evaluation"]["ate"]["rmse"],
                             "ate_rmse_odometry_m": metrics["evaluation_odometry"]["ate"]["rmse"],
                             "loops": metrics["loops"]["accepted"], "scans_per_s": metrics["scans_per_s"],
                             "odometry": metrics["odometry"]["kind"],
                             "profile": {k: profile[k] for k in ("pattern", "rings", "azimuth_deg", "points_per_scan")},
                             "profile_settings": [s["key"] for s in profile["settings"]]}
            print(f"{name}: {results[name]['ate_rmse_m']:.4f} m", flush=True)
    table = Table(title=f"simulator, {args.duration:.0f} s route: slam-app map defaults, then the rosette per backend")
    for column in ("lidar", "profile", "odometry", "ATE m", "odometry-only ATE m", "loops", "scans/s"):
        table.add_column(column)
    for name, r in results.items():
        p = r["profile"]
        table.add_row(name, f"{p['pattern']}, {p['azimuth_deg']:.0f} deg, {p['points_per_scan']} pts", r["odometry"],
                      f"{r['ate_rmse_m']:.4f}", f"{r['ate_rmse_odometry_m']:.4f}", str(r["loops"]),
                      f"{r['scans_per_s']:.1f}")
    ratio = results["rosette 70 deg"]["ate_rmse_m"] / results["spinning 64-beam"]["ate_rmse_m"]
    console = Console(width=140)
    console.print(table)
    console.print(f"ATE ratio rosette / spinning: {ratio:.2f}")
    out = write_results(
        args.out, "sim_solid_state", {"command": f"python bench/sim_solid_state.py --duration {args.duration:g}",
                               "results": results, "ate_ratio_rosette_vs_spinning": ratio})
    console.print(f"wrote {out}")


if __name__ == "__main__":
    main()
