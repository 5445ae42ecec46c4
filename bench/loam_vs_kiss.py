"""LOAM features vs KISS-ICP vs the two hybrids, as slam-app lidar odometry on the same real
scans, in one run: ATE, RPE, scans/s, registration ms and peak RSS per variant.

    python bench/loam_vs_kiss.py [--data kitti|livox] [--out bench/results]

Each variant runs `run_mapping` in its own process (so that peak RSS is its own) with the pose
graph off (`graph.enabled: false`): this compares front-ends. kitti = kitti_hdl64_101 with its
poses; livox = livox_avia_hku_loop with the livox preset against optimized_poses.txt.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

from bench_json import write_results
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
DATASETS = {
    "kitti": (DATA / "kitti_hdl64_101", None, None),
    "livox": (DATA / "livox_avia_hku_loop", "livox", DATA / "livox_avia_hku_loop" / "optimized_poses.txt"),
}
VARIANTS = {
    "kiss": {"odometry": "kiss"},
    "loam": {"odometry": "loam"},
    "hybrid kiss->loam": {"odometry": "hybrid", "hybrid_order": "kiss_then_loam"},
    "hybrid loam->kiss": {"odometry": "hybrid", "hybrid_order": "loam_then_kiss"},
}
# the sweep of lidar.loam.still_hypothesis_margin is a batch plan: bench/plans/livox_still_margin.yaml


def worker(data_key: str, variant: str, workdir: Path) -> dict:
    import numpy as np

    from slam_app.config import load_config
    from slam_app.datasets import open_dataset
    from slam_app.evaluation import evaluate
    from slam_app.pipelines.lidar import run_mapping
    from slam_app.session import RunDirectory, load_run

    folder, preset, gt = DATASETS[data_key]
    config = load_config(preset=preset)
    config.graph.enabled = False
    if gt is not None:
        config.dataset.gt_path = str(gt)
    settings = VARIANTS[variant]
    config.lidar.odometry = settings["odometry"]
    if "hybrid_order" in settings:
        config.lidar.loam.hybrid_order = settings["hybrid_order"]
    dataset = open_dataset(folder, config.dataset)
    run = RunDirectory.create(workdir / "".join(c if c.isalnum() or c == "." else "_" for c in variant))
    metrics = run_mapping(dataset, config, run)
    trajectory = load_run(run.path).trajectory
    ev = evaluate(trajectory, dataset.ground_truth, 0.05)
    register_ms = np.loadtxt(run.path / "scan_timing.csv", delimiter=",", skiprows=1, usecols=2, ndmin=1)
    return {"ate_rmse_m": ev["ate"]["rmse"], "rpe_rmse_m": ev["rpe"]["translation_m"]["rmse"],
            "rpe_rot_deg": ev["rpe"]["rotation_deg"]["rmse"], "scans_per_s": metrics["scans_per_s"],
            "register_ms_median": float(np.median(register_ms)),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "scans": int(metrics["frames"]["registered"])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", choices=sorted(DATASETS), default="kitti")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--workdir", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.data, args.worker, args.workdir)))
        return
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for variant in VARIANTS:
            done = subprocess.run([sys.executable, __file__, "--data", args.data, "--worker", variant,
                                   "--workdir", tmp], capture_output=True, text=True)
            if done.returncode != 0:
                results[variant] = {"error": (done.stderr.strip().splitlines() or ["?"])[-1]}
                continue
            results[variant] = json.loads(done.stdout.strip().splitlines()[-1])
    table = Table(title=f"{DATASETS[args.data][0].name}: lidar odometry front-ends (pose graph off)")
    for column in ("odometry", "ATE rmse m", "RPE m", "RPE deg", "scans/s", "register ms", "peak RSS MB"):
        table.add_column(column)
    for variant, r in results.items():
        if "error" in r:
            table.add_row(variant, "failed", r["error"][:50], "", "", "", "")
            continue
        table.add_row(variant, f"{r['ate_rmse_m']:.4f}", f"{r['rpe_rmse_m']:.4f}", f"{r['rpe_rot_deg']:.3f}",
                      f"{r['scans_per_s']:.1f}", f"{r['register_ms_median']:.0f}", f"{r['peak_rss_mb']:.0f}")
    console = Console()
    console.print(table)
    if "error" not in results.get("kiss", {"error": 1}):
        for variant, r in results.items():
            if variant != "kiss" and "error" not in r:
                console.print(f"{variant}: ATE ratio vs kiss {r['ate_rmse_m'] / results['kiss']['ate_rmse_m']:.3f}, "
                              f"throughput ratio {r['scans_per_s'] / results['kiss']['scans_per_s']:.3f}")
    out = write_results(
        args.out, f"loam_vs_kiss_{args.data}", {"data": str(DATASETS[args.data][0]), "results": results})
    console.print(f"wrote {out}")


if __name__ == "__main__":
    main()
