"""Plain kiss-icp (its Python API, scans read with laspy) against `slam-app map` on the same
real scans, in one run: ATE of both against the reference, throughput ratio.

    python bench/kiss_vs_slamapp.py [--data ../shared/data/kitti_hdl64_101] [--repeats 2] [--out bench/results]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import laspy
import numpy as np
from bench_json import write_results
from kiss_icp.config import load_config as kiss_load_config
from kiss_icp.kiss_icp import KissICP
from rich.console import Console
from rich.table import Table

from slam_app.config import load_config
from slam_app.datasets import open_dataset
from slam_app.evaluation import evaluate
from slam_app.pipelines.lidar import run_mapping
from slam_app.session import RunDirectory, load_run
from slam_app.trajectory import Trajectory

REPO = Path(__file__).resolve().parents[1]


def plain_kiss(files: list[Path], stamps: np.ndarray) -> tuple[Trajectory, float]:
    """kiss-icp defaults (max range 100 m, voxel 1 m), no slam_app code in the loop."""
    odometry = KissICP(kiss_load_config(None))
    poses = []
    start = time.perf_counter()
    for path in files:
        las = laspy.read(path)
        odometry.register_frame(np.c_[las.x, las.y, las.z], np.empty(0))
        poses.append(odometry.last_pose.copy())
    elapsed = time.perf_counter() - start
    return Trajectory(stamps.copy(), np.stack(poses)), len(files) / elapsed


def slam_app_run(data: Path, workdir: Path, name: str, backend: bool = True) -> tuple[Trajectory, float, float]:
    config = load_config()
    config.graph.enabled = backend
    dataset = open_dataset(data, config.dataset)
    run = RunDirectory.create(workdir / name)
    start = time.perf_counter()
    metrics = run_mapping(dataset, config, run)
    end_to_end = dataset.lidar_count() / (time.perf_counter() - start)
    return load_run(run.path).trajectory, metrics["scans_per_s"], end_to_end


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "kitti_hdl64_101")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()

    dataset = open_dataset(args.data)
    reference = dataset.ground_truth
    files = dataset.files
    rows = {"plain kiss-icp": [], "slam-app map": [], "slam-app map, no pose graph": []}
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(args.repeats):  # interleaved, so that machine noise hits both alike
            trajectory, rate = plain_kiss(files, dataset.stamps)
            rows["plain kiss-icp"].append((evaluate(trajectory, reference, 0.05), rate, rate))
            trajectory, rate, e2e = slam_app_run(args.data, Path(tmp), f"run{repeat}")
            rows["slam-app map"].append((evaluate(trajectory, reference, 0.05), rate, e2e))
            trajectory, rate, e2e = slam_app_run(args.data, Path(tmp), f"run{repeat}_nograph", backend=False)
            rows["slam-app map, no pose graph"].append((evaluate(trajectory, reference, 0.05), rate, e2e))

    table = Table(title=f"{args.data.name}: {len(files)} scans, best of {args.repeats}")
    for column in ("pipeline", "ATE rmse m", "RPE rmse m", "scans/s (loop)", "scans/s (end to end)"):
        table.add_column(column)
    results = {}
    for name, runs in rows.items():
        best = max(runs, key=lambda r: r[1])
        ev = best[0]
        results[name] = {"ate_rmse_m": ev["ate"]["rmse"], "rpe_rmse_m": ev["rpe"]["translation_m"]["rmse"],
                         "scans_per_s_loop": best[1], "scans_per_s_end_to_end": best[2],
                         "all_loop_rates": [r[1] for r in runs]}
        table.add_row(name, f"{ev['ate']['rmse']:.4f}", f"{ev['rpe']['translation_m']['rmse']:.4f}",
                      f"{best[1]:.1f}", f"{best[2]:.1f}")
    ratio = results["slam-app map"]["scans_per_s_loop"] / results["plain kiss-icp"]["scans_per_s_loop"]
    ratio_e2e = results["slam-app map"]["scans_per_s_end_to_end"] / results["plain kiss-icp"]["scans_per_s_loop"]
    bare = results["slam-app map, no pose graph"]["scans_per_s_loop"] / results["plain kiss-icp"]["scans_per_s_loop"]
    console = Console()
    console.print(table)
    console.print(f"throughput ratio without the pose graph / loop search: {bare:.3f} (loop)")
    console.print(f"throughput ratio slam-app / plain kiss-icp: {ratio:.3f} (loop), {ratio_e2e:.3f} (end to end, "
                  "incl. map.ply and evaluation)")
    out = write_results(
        args.out, "kiss_vs_slamapp", {"data": str(args.data), "scans": len(files), "repeats": args.repeats,
                               "results": results, "throughput_ratio_loop": ratio,
                               "throughput_ratio_end_to_end": ratio_e2e,
                               "throughput_ratio_loop_no_pose_graph": bare})
    console.print(f"wrote {out}")


if __name__ == "__main__":
    main()
