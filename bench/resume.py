"""What `map --resume` costs and gives back, side by side in one run on the same scans: an
uninterrupted `slam-app map` and one killed with SIGKILL once (after a given share of the scans)
then resumed. Reports each run's wall time, the checkpoints written (count, total seconds, size
of the last), the scans the resumed run redid, and the largest difference between the two
optimised trajectories.

    python bench/resume.py [--data kitti livox] [--kill-at 0.6] [--out bench/results]

kitti = kitti_hdl64_101 (default config); livox = livox_avia_hku_loop (livox preset, against its
optimized_poses.txt). Both runs use the default `run.checkpoint_interval_s`.
"""

from __future__ import annotations

import argparse
import json
import signal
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
DATASETS = {
    "kitti": (DATA / "kitti_hdl64_101", []),
    "livox": (DATA / "livox_avia_hku_loop", ["--preset", "livox", "--gt",
                                             DATA / "livox_avia_hku_loop" / "optimized_poses.txt"]),
}


def _map(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "slam_app.cli", "map", *map(str, args)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _lines(path: Path) -> int:
    return len(path.read_text().splitlines()) if path.is_file() else 0


def measure(key: str, kill_at: float, workdir: Path) -> dict:
    import numpy as np

    from slam_app.trajectory import read_tum

    folder, options = DATASETS[key]
    straight = workdir / f"{key}_straight"
    t0 = time.perf_counter()
    process = _map(folder, "--out", straight, *options)
    _, stderr = process.communicate()
    straight_s = time.perf_counter() - t0
    if process.returncode != 0:
        raise RuntimeError(stderr)
    total = json.loads((straight / "metrics.json").read_text())["frames"]["scans_seen"]

    killed = workdir / f"{key}_killed"
    t0 = time.perf_counter()
    process = _map(folder, "--out", killed, *options)
    target = int(kill_at * total)
    while _lines(killed / "trajectory_tum.txt") < target:
        time.sleep(0.02)
    checkpoint = killed / "checkpoint.pkl"
    checkpoint_mb = checkpoint.stat().st_size / 1e6 if checkpoint.is_file() else 0.0
    process.send_signal(signal.SIGKILL)
    process.wait()
    first_s = time.perf_counter() - t0
    on_disk = _lines(killed / "trajectory_tum.txt")
    t0 = time.perf_counter()
    process = _map(folder, "--out", killed, "--resume")
    _, stderr = process.communicate()
    resume_s = time.perf_counter() - t0
    if process.returncode != 0:
        raise RuntimeError(stderr)

    a, b = read_tum(straight / "trajectory_tum.txt"), read_tum(killed / "trajectory_tum.txt")
    metrics = {name: json.loads((run / "metrics.json").read_text()) for name, run in
               (("straight", straight), ("resumed", killed))}
    resumed_from = metrics["resumed"]["resumed"][0]["from_scan"]
    stages = metrics["straight"]["stages"]
    return {
        "data": key, "scans": total, "straight_wall_s": straight_s, "killed_after_scans": on_disk,
        "first_part_wall_s": first_s, "resume_wall_s": resume_s, "resumed_from_scan": resumed_from,
        "scans_redone": on_disk - resumed_from,
        "checkpoint_total_s": stages.get("checkpoint", {}).get("total_ms", 0.0) / 1e3,
        "checkpoint_share": stages.get("checkpoint", {}).get("total_ms", 0.0) / 1e3
        / metrics["straight"]["wall_time_s"],
        "checkpoint_mb_at_kill": checkpoint_mb,
        "max_pose_difference_m": float(np.abs(a.poses[:, :3, 3] - b.poses[:, :3, 3]).max()),
        "ate_straight_m": metrics["straight"]["evaluation"]["ate"]["rmse"],
        "ate_resumed_m": metrics["resumed"]["evaluation"]["ate"]["rmse"],
        "loops_straight": metrics["straight"]["loops"]["accepted"],
        "loops_resumed": metrics["resumed"]["loops"]["accepted"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", nargs="+", choices=sorted(DATASETS), default=["kitti", "livox"])
    parser.add_argument("--kill-at", type=float, default=0.6, help="share of the scans written before the kill")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rows = [measure(key, args.kill_at, Path(tmp)) for key in args.data]
    table = Table(title="map vs map killed once + map --resume (same scans, same machine)")
    for column in ("data", "scans", "straight s", "killed after", "resumed from", "1st part s", "resume s",
                   "ckpt s (share)", "ckpt MB", "max |dp| m", "ATE m (both)", "loops"):
        table.add_column(column)
    for r in rows:
        table.add_row(r["data"], str(r["scans"]), f"{r['straight_wall_s']:.1f}", str(r["killed_after_scans"]),
                      str(r["resumed_from_scan"]), f"{r['first_part_wall_s']:.1f}", f"{r['resume_wall_s']:.1f}",
                      f"{r['checkpoint_total_s']:.3f} ({100 * r['checkpoint_share']:.2f}%)",
                      f"{r['checkpoint_mb_at_kill']:.1f}", f"{r['max_pose_difference_m']:.1e}",
                      f"{r['ate_straight_m']:.4f} / {r['ate_resumed_m']:.4f}",
                      f"{r['loops_straight']} / {r['loops_resumed']}")
    Console(width=200).print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S")
    path = args.out / f"resume_{stamp}.json"
    path.write_text(json.dumps({"command": " ".join(sys.argv), "kill_at": args.kill_at, "rows": rows}, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
