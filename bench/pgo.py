"""`slam-app optimize` against a direct gtsam run on the SE-Sync pose graphs, in one run:
final error, time, and the ratio; plus Dog-Leg and Gauss-Newton at the same optimum.

    python bench/pgo.py [--graphs tinyGrid3D smallGrid3D ...] [--out bench/results]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import gtsam
from rich.console import Console
from rich.table import Table

from slam_app.graph.optimize import PRIOR_SIGMA, optimize_g2o

REPO = Path(__file__).resolve().parents[1]
DEFAULT = ["tinyGrid3D", "smallGrid3D", "parking-garage", "sphere2500", "torus3D", "cubicle", "kitti_00"]


def direct_gtsam(path: Path, is3d: bool) -> tuple[float, float]:
    """gtsam alone: readG2o, prior on the first key, LM (100 iterations). Time excludes I/O."""
    graph, initial = gtsam.readG2o(str(path), is3d)
    first = min(initial.keys())
    if is3d:
        noise = gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_SIGMA)
        graph.add(gtsam.PriorFactorPose3(first, initial.atPose3(first), noise))
    else:
        noise = gtsam.noiseModel.Isotropic.Sigma(3, PRIOR_SIGMA)
        graph.add(gtsam.PriorFactorPose2(first, initial.atPose2(first), noise))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    start = time.perf_counter()
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    return graph.error(result), time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "pose_graphs")
    parser.add_argument("--graphs", nargs="*", default=DEFAULT)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    table = Table(title="pose-graph optimisation (time: optimiser only)")
    for column in ("graph", "poses", "gtsam LM error", "ours LM error", "rel diff", "gtsam s", "ours s",
                   "ratio", "dogleg error", "dogleg s", "GN error", "GN s"):
        table.add_column(column)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.graphs:
            path = args.data / f"{name}.g2o"
            ours = optimize_g2o(path, Path(tmp) / "out.g2o", "lm")
            ref_error, ref_time = direct_gtsam(path, ours.is3d)
            dogleg = optimize_g2o(path, None, "dogleg")
            gn = optimize_g2o(path, None, "gn")
            rel = abs(ours.final_error - ref_error) / max(abs(ref_error), 1e-12)
            row = {"graph": name, "poses": ours.vertices, "gtsam_error": ref_error, "ours_error": ours.final_error,
                   "relative_difference": rel, "gtsam_s": ref_time, "ours_s": ours.seconds,
                   "time_ratio": ours.seconds / ref_time, "dogleg_error": dogleg.final_error,
                   "dogleg_s": dogleg.seconds, "gn_error": gn.final_error, "gn_s": gn.seconds}
            rows.append(row)
            table.add_row(name, str(ours.vertices), f"{ref_error:.6g}", f"{ours.final_error:.6g}", f"{rel:.1e}",
                          f"{ref_time:.3f}", f"{ours.seconds:.3f}", f"{row['time_ratio']:.2f}",
                          f"{dogleg.final_error:.6g}", f"{dogleg.seconds:.3f}", f"{gn.final_error:.6g}",
                          f"{gn.seconds:.3f}")
    Console().print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    out = args.out / f"pgo_{datetime.now(timezone.utc):%Y%m%dT%H%M%S}.json"
    out.write_text(json.dumps(rows, indent=2))
    Console().print(f"wrote {out}")


if __name__ == "__main__":
    main()
