"""Frame gaps: kitti_hdl64_101 with 14 of its scans dropped in five gaps of 2 to 4 scans (made at
run time, never committed), mapped by each odometry backend with the motion guess scaled across
the gaps (``lidar.gap_scaled_guess``, the default) and without: SE3 ATE against poses.txt.

    python bench/frame_gaps.py [--out bench/results]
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
from slam_app.datasets.derived import derive_scan_folder
from slam_app.pipelines.lidar import run_mapping
from slam_app.session import RunDirectory

REPO = Path(__file__).resolve().parents[1]
KITTI = REPO.parent / "shared" / "data" / "kitti_hdl64_101"
SKIPPED = {15, 16, 17, 35, 36, 50, 51, 52, 53, 70, 71, 85, 86, 87}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = derive_scan_folder(KITTI, Path(tmp) / "gaps", [i for i in range(101) if i not in SKIPPED])
        for odometry in ("kiss", "loam", "genz"):
            results[odometry] = {}
            for scaled in (True, False):
                config = load_config(settings={"lidar.odometry": odometry, "lidar.gap_scaled_guess": scaled})
                run = RunDirectory.create(Path(tmp) / f"{odometry}_{scaled}")
                metrics = run_mapping(open_dataset(folder, config.dataset), config, run)
                results[odometry]["scaled" if scaled else "one step"] = {
                    "ate_rmse_m": metrics["evaluation"]["ate"]["rmse"],
                    "gap_scaled_guesses": metrics["odometry"]["gap_scaled_guesses"]}
    table = Table(title=f"kitti_hdl64_101 with {len(SKIPPED)} scans dropped in five gaps: SE3 ATE (m)")
    for column in ("odometry", "guess scaled across gaps", "one step of constant velocity", "scaled guesses"):
        table.add_column(column)
    for odometry, row in results.items():
        table.add_row(odometry, f"{row['scaled']['ate_rmse_m']:.4f}", f"{row['one step']['ate_rmse_m']:.4f}",
                      str(row["scaled"]["gap_scaled_guesses"]))
    console = Console(width=120)
    console.print(table)
    out = write_results(
        args.out, "frame_gaps", {"command": "python bench/frame_gaps.py", "skipped_scans": sorted(SKIPPED),
                               "results": results})
    console.print(f"wrote {out}")


if __name__ == "__main__":
    main()
