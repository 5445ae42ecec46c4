"""`slam-app batch` on the real lidar recordings and the simulator with a 3-value voxel sweep:
wall time with 1 and 2 workers on the same plan, the same runs as `slam-app map` alone (each
with its batch run's config.yaml), and whether every ATE matches.

    python bench/batch_scaling.py [--recordings kitti livox sim] [--sim-duration 30] [--out bench/results]

Recordings: kitti = kitti_hdl64_101 (defaults; voxel 0.75 / 1.0 / 1.25 m), livox =
livox_avia_hku_loop (livox preset against optimized_poses.txt; voxel 0.4 / 0.5 / 0.6 m), sim =
the simulator's town loop (seed 0, --sim-duration s; voxel 0.75 / 1.0 / 1.25 m). Ray's overhead
per run = (1-worker batch wall - sum of the single `slam-app map` walls) / runs; a single map
pays its own interpreter start, a Ray worker is reused.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"


def plan_text(recordings: list[str], sim_duration: float) -> str:
    entries, configurations = [], []
    if "kitti" in recordings:
        entries.append(f"  - {{name: kitti, path: {DATA / 'kitti_hdl64_101'}}}")
    if "sim" in recordings:
        from slam_app.sim.sequence import SimConfig, cached_sequence

        sequence = cached_sequence(SimConfig(duration_s=sim_duration))
        entries.append(f"  - {{name: sim, path: {sequence / 'lidar'}}}")
    spinning = [r for r in ("kitti", "sim") if r in recordings]
    if spinning:
        configurations.append(f"  - {{name: default, recordings: {spinning}, "
                              "sweep: {lidar.kiss.mapping.voxel_size: [0.75, 1.0, 1.25]}}")
    if "livox" in recordings:
        folder = DATA / "livox_avia_hku_loop"
        entries.append(f"  - {{name: livox, path: {folder}, gt: {folder / 'optimized_poses.txt'}}}")
        configurations.append("  - {name: livox, preset: livox, recordings: [livox], "
                              "sweep: {lidar.kiss.mapping.voxel_size: [0.4, 0.5, 0.6]}}")
    return ("recordings:\n" + "\n".join(entries) + "\nconfigurations:\n" + "\n".join(configurations)
            + "\nresources: {num_cpus: 1, memory_gb: 3}\n")


def timed(command: list[str]) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True)
    return time.perf_counter() - t0, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recordings", nargs="+", choices=["kitti", "livox", "sim"], default=["kitti", "livox", "sim"])
    parser.add_argument("--sim-duration", type=float, default=30.0)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    cli = [sys.executable, "-m", "slam_app.cli"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        plan = tmp / "plan.yaml"
        plan.write_text(plan_text(args.recordings, args.sim_duration))
        walls, rows = {}, {}
        for workers in (1, 2):
            out = tmp / f"batch_{workers}"
            walls[workers], result = timed(cli + ["batch", str(plan), "--out", str(out), "--workers", str(workers)])
            if result.returncode != 0:
                raise RuntimeError(result.stderr[-2000:])
            rows[workers] = json.loads((out / "results.json").read_text())["runs"]
        singles = []
        for row in rows[1]:
            run_dir = Path(row["run_dir"])
            invocation = json.loads((run_dir / "invocation.json").read_text())
            alone = tmp / "alone" / row["name"]
            wall, result = timed(cli + ["map", invocation["data"], "--out", str(alone), "--config",
                                        str(run_dir / "config.yaml")])
            if result.returncode != 0:
                raise RuntimeError(result.stderr[-2000:])
            metrics = json.loads((alone / "metrics.json").read_text())
            same_trajectory = (alone / "trajectory_tum.txt").read_text() == (run_dir / "trajectory_tum.txt").read_text()
            singles.append({"name": row["name"], "wall_s": wall, "ate_alone_m": metrics["evaluation"]["ate"]["rmse"],
                            "ate_batch_1_m": row["ate_rmse_m"],
                            "ate_batch_2_m": next(r["ate_rmse_m"] for r in rows[2] if r["name"] == row["name"]),
                            "same_trajectory_file": same_trajectory, "loops": row["loops_accepted"],
                            "scans": row["scans"]})
    overhead = (walls[1] - sum(s["wall_s"] for s in singles)) / len(singles)
    table = Table(title=f"slam-app batch, {len(singles)} runs: 1 worker {walls[1]:.1f} s, 2 workers {walls[2]:.1f} s "
                        f"({walls[1] / walls[2]:.2f}x); Ray overhead per run vs map alone {overhead:+.1f} s")
    for column in ("run", "scans", "loops", "ATE alone m", "ATE batch (1 w)", "ATE batch (2 w)", "same file",
                   "map alone s"):
        table.add_column(column)
    for s in singles:
        table.add_row(s["name"], str(s["scans"]), str(s["loops"]), f"{s['ate_alone_m']:.4f}",
                      f"{s['ate_batch_1_m']:.4f}", f"{s['ate_batch_2_m']:.4f}", str(s["same_trajectory_file"]),
                      f"{s['wall_s']:.1f}")
    Console(width=200).print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S")
    path = args.out / f"batch_scaling_{stamp}.json"
    path.write_text(json.dumps({"command": " ".join(sys.argv), "wall_s": walls, "overhead_per_run_s": overhead,
                                "runs": singles}, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
