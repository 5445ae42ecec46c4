"""Is loop verification bit-reproducible? The same two real KITTI scans (kitti_hdl64_101 scans 3
and 0, 0.5 m voxels, a 2 m guess) verified again and again in one process: the largest
difference of the ICP transform and of the edge information across the repeats, and the same
for our own information (``registration_information``) as the control.

    python bench/loop_icp_determinism.py [--repeats 8] [--out bench/results]

Run it with OMP_NUM_THREADS=1 in the environment too: the figure does not depend on OpenMP's threads.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"


def main() -> None:
    from slam_app.config import load_config
    from slam_app.datasets import open_dataset
    from slam_app.lidar.information import registration_information
    from slam_app.loop.verify import VerifyParams, verify_loop
    from slam_app.pointcloud import voxel_downsample
    from slam_app.types import LidarScan

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=8)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    config = load_config()
    scans = [s for s in open_dataset(DATA / "kitti_hdl64_101", config.dataset).stream(0, 4) if isinstance(s, LidarScan)]
    source, target = voxel_downsample(scans[3].points, 0.5), voxel_downsample(scans[0].points, 0.5)
    loop = config.loop
    params = VerifyParams(tuple(loop.icp_correspondence_schedule_m), loop.min_fitness, loop.max_rmse_m,
                          effective_points=loop.effective_points, voxel_size=loop.icp_voxel_m)
    guess = np.eye(4)
    guess[0, 3] = 2.0
    results = [verify_loop(source, target, guess, params) for _ in range(args.repeats)]
    transform = max(float(np.abs(r.T_target_source - results[0].T_target_source).max()) for r in results)
    information = max(float(np.abs(r.quality.information - results[0].quality.information).max()) for r in results)
    scale = float(np.abs(results[0].quality.information).max())
    ours = [registration_information(source, target, results[0].T_target_source, 1.0, 100) for _ in range(4)]
    control = max(float(np.abs(q.information - ours[0].information).max()) for q in ours)
    row = {"repeats": args.repeats, "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
           "icp_transform_max_abs_diff": transform, "icp_information_max_abs_diff": information,
           "icp_information_max_abs": scale, "registration_information_max_abs_diff": control}
    print(f"OMP_NUM_THREADS={row['omp_num_threads']}: open3d ICP transform differs by up to {transform:.1e}, its "
          f"information by {information:.1e} of {scale:.1e}; registration_information by {control:.1e} "
          f"({args.repeats} repeats of one verification)")
    args.out.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S")
    path = args.out / f"loop_icp_determinism_{stamp}.json"
    path.write_text(json.dumps({"command": " ".join(sys.argv), **row}, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
