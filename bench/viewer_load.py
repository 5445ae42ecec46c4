"""How long the viewer takes, server side, to have a large map ready: a real KITTI run with its
map.ply replaced by N points spread over the same extent.

    python bench/viewer_load.py [--points 1000000] [--out bench/results]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_json import write_results

from slam_app.config import load_config
from slam_app.datasets import open_dataset
from slam_app.mapping import write_cloud
from slam_app.pipelines.lidar import run_mapping
from slam_app.session import RunDirectory
from slam_app.viewer.app import RunViewer

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "kitti_hdl64_101")
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run = RunDirectory.create(Path(tmp) / "run")
        run_mapping(open_dataset(args.data), load_config(), run, max_frames=30)
        rng = np.random.default_rng(0)
        points = rng.uniform([-10, -40, -3], [95, 40, 15], size=(args.points, 3))
        write_cloud(run.path / "map.ply", points)
        start = time.perf_counter()
        viewer = RunViewer(run.path, "127.0.0.1", 8123, point_budget=args.points)
        seconds = time.perf_counter() - start
        shown = len(viewer.map_points)
        viewer.stop()
        shutil.rmtree(run.path)
    print(f"{shown} map points ready in the viewer (server side) in {seconds:.2f} s")
    out = write_results(args.out, "viewer_load", {"points": shown, "seconds": seconds})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
