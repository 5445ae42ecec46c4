"""Any lidar with no flags: `slam-app map` defaults (the sensor profile chooses) against the
named preset, plain kiss-icp (its defaults), and our pipeline with each registration
(``--lidar-odometry kiss | loam | genz``, the rest as the profile sets it), on the real recordings and on
pseudo-sensors derived from them at run time (never committed): kitti_hdl64_101 with 32 and 16
of its 64 rings, every 5th scan (2 Hz), a 70 deg forward view, and the Livox loop at half its
points. One table: data set x variant, SE3 ATE against the reference and scans/s, and the profile
each default run measured, and the ratios the issue checks: default / plain kiss-icp (<= 1.1) and
LOAM / plain kiss-icp (< 2: LOAM does not diverge).

    python bench/any_lidar.py [--only kitti,livox,...] [--out bench/results]

The profile leaves KISS-ICP's voxel and range at kiss-icp's defaults (``lidar/sensor_defaults.py``),
so "plain kiss-icp with the profile's voxel / range" is the kiss-icp column itself. Each run goes in
its own process (kiss-icp's thread count is process-wide). The references:
kitti_hdl64_101's poses.txt (the lines of the kept scans), the Livox loop's optimized_poses.txt.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_json import write_results
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
KITTI = DATA / "kitti_hdl64_101"
LIVOX = DATA / "livox_avia_hku_loop"

# name: (source, preset, derivation for datasets/derived.py or None for the recording itself)
RECORDINGS = {
    "kitti_hdl64_101": (KITTI, "kitti", None),
    "kitti 32 rings": (KITTI, "kitti", {"ring_step": 2}),
    "kitti 16 rings": (KITTI, "kitti", {"ring_step": 4}),
    "kitti 2 Hz": (KITTI, "kitti", {"step": 5}),
    "kitti 70 deg view": (KITTI, "kitti", {"forward_fov_deg": 70.0}),
    "livox_avia_hku_loop": (LIVOX, "livox", None),
    "livox half points": (LIVOX, "livox", {"drop_fraction": 0.5}),
}
VARIANTS = ("default", "preset", "kiss-icp", "kiss", "loam", "genz")


def derive(name: str, workdir: Path) -> Path:
    from slam_app.config import DatasetConfig
    from slam_app.datasets.base import frame_range
    from slam_app.datasets.derived import derive_scan_folder
    from slam_app.datasets.scan_folder import ScanFolderDataset

    source, _, derivation = RECORDINGS[name]
    if derivation is None:
        return source
    derivation = dict(derivation)
    count = ScanFolderDataset(source, DatasetConfig()).lidar_count()
    indices = list(frame_range(count, 0, None))[::derivation.pop("step", 1)]
    poses = "optimized_poses.txt" if source == LIVOX else "poses.txt"
    out = workdir / "".join(c if c.isalnum() else "_" for c in name)
    return derive_scan_folder(source, out, indices, seed=0, poses_file=poses, **derivation)


def plain_kiss(folder: Path) -> tuple:
    """kiss-icp with its own defaults (max range 100 m, voxel 1 m), scans read by our reader;
    its rate counts registration only (the scans are read before the clock starts), where the
    other variants' counts their whole scan loop: the peer's figure is the kinder one."""
    import numpy as np
    from kiss_icp.config import load_config as kiss_load_config
    from kiss_icp.kiss_icp import KissICP

    from slam_app.config import DatasetConfig
    from slam_app.datasets.pointcloud_io import read_cloud
    from slam_app.datasets.scan_folder import ScanFolderDataset
    from slam_app.trajectory import Trajectory

    dataset = ScanFolderDataset(folder, DatasetConfig())
    odometry = KissICP(kiss_load_config(None))
    poses = []
    scans = [read_cloud(path).points for path in dataset.files]
    start = time.perf_counter()
    for points in scans:
        odometry.register_frame(points, np.empty(0))
        poses.append(odometry.last_pose.copy())
    rate = len(dataset.files) / (time.perf_counter() - start)
    return Trajectory(dataset.stamps.copy(), np.stack(poses)), rate, dataset


def worker(name: str, folder: Path, variant: str, workdir: Path) -> dict:
    from slam_app.config import load_config
    from slam_app.datasets import open_dataset
    from slam_app.evaluation import evaluate
    from slam_app.pipelines.lidar import run_mapping
    from slam_app.session import RunDirectory, load_run

    gt = {"dataset.gt_path": str(folder / ("optimized_poses.txt" if (folder / "optimized_poses.txt").is_file()
                                          else "poses.txt"))}
    if variant == "kiss-icp":
        trajectory, rate, dataset = plain_kiss(folder)
        dataset = open_dataset(folder, load_config(settings=gt).dataset)
        ev = evaluate(trajectory, dataset.ground_truth, 0.05)
        return {"ate_rmse_m": ev["ate"]["rmse"], "scans_per_s": rate}
    preset = RECORDINGS[name][1] if variant == "preset" else None
    settings = dict(gt, **({"lidar.odometry": variant} if variant in ("kiss", "loam", "genz") else {}))
    config = load_config(preset=preset, settings=settings)
    dataset = open_dataset(folder, config.dataset)
    run = RunDirectory.create(workdir / f"{variant}_{time.monotonic_ns()}")
    metrics = run_mapping(dataset, config, run)
    ev = evaluate(load_run(run.path).trajectory, dataset.ground_truth, 0.05)
    profile = metrics["sensor_profile"]
    return {"ate_rmse_m": ev["ate"]["rmse"], "scans_per_s": metrics["scans_per_s"],
            "loops": metrics.get("loops", {}).get("accepted", 0),
            "profile": {k: profile.get(k) for k in ("pattern", "rings", "ring_source", "azimuth_deg", "period_s")},
            "profile_settings": [s["key"] for s in profile.get("settings", [])]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", help="comma-separated recording names (default: all)")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    parser.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    parser.add_argument("--workdir", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        name, folder, variant = args.worker
        print(json.dumps(worker(name, Path(folder), variant, args.workdir)))
        return
    names = list(RECORDINGS) if not args.only else [n.strip() for n in args.only.split(",")]
    results: dict[str, dict] = {}
    console = Console()
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            folder = derive(name, Path(tmp))
            results[name] = {}
            for variant in VARIANTS:
                done = subprocess.run([sys.executable, __file__, "--worker", name, str(folder), variant,
                                       "--workdir", tmp], capture_output=True, text=True)
                if done.returncode != 0:
                    results[name][variant] = {"error": (done.stderr.strip().splitlines() or ["?"])[-1]}
                else:
                    results[name][variant] = json.loads(done.stdout.strip().splitlines()[-1])
                r = results[name][variant]
                line = r["error"] if "error" in r else f"ATE {r['ate_rmse_m']:.4f} m, {r['scans_per_s']:.1f} scans/s"
                console.print(f"{name} / {variant}: {line}")
    table = Table(title="any lidar: SE3 ATE (m) / scans/s per variant; the profile of the default run")
    table.add_column("recording")
    for variant in VARIANTS:
        table.add_column(variant)
    table.add_column("default / kiss-icp")
    table.add_column("loam / kiss-icp")
    table.add_column("profile (default run)")
    for name, row in results.items():
        cells = []
        for variant in VARIANTS:
            r = row[variant]
            cells.append("failed" if "error" in r else f"{r['ate_rmse_m']:.3f} / {r['scans_per_s']:.1f}")
        plain = row["kiss-icp"].get("ate_rmse_m")
        ratios = {v: (row[v]["ate_rmse_m"] / plain if plain and "error" not in row[v] else None)
                  for v in ("default", "loam")}
        row["default_vs_kiss_icp"], row["loam_vs_kiss_icp"] = ratios["default"], ratios["loam"]
        p = row["default"].get("profile", {})
        described = (f"{p.get('pattern')}, {p.get('rings')} rings, {p.get('azimuth_deg', 0):.0f} deg, "
                     f"{p.get('period_s') or 0:.2f} s") if p else ""
        table.add_row(name, *cells, *("" if r is None else f"{r:.2f}" for r in ratios.values()), described)
    console.print(table)
    out = write_results(
        args.out, "any_lidar", {"command": "python bench/any_lidar.py" + (f" --only {args.only}" if args.only else ""),
                               "results": results})
    console.print(f"wrote {out}")


if __name__ == "__main__":
    main()
