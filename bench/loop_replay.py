"""The loops' iSAM2 cost as the graph grows, replayed from a finished run's graph.json.

    python bench/loop_replay.py RUN_DIR [--batch 4] [--out bench/results]

The run's odometry and accepted loop edges (poses only: no IMU variables, so each update is
cheaper than in the run, but the graph's shape is the run's) are added to a fresh iSAM2
(Cholesky, relinearisation threshold 0.1 as the pose graph's default) one keyframe at a
time, every update timed, three ways side by side:

- as run: each loop in the update of the keyframe that found it;
- to the latest pass: each loop tied instead to the most recent keyframe of an earlier pass
  within 3 m of the new one (measured from the run's optimised poses), so that no loop reaches
  back further than one lap: whether a loop's cost comes from how far back it reaches;
- batched: the keyframes' factors held back while loops are pending, one update once
  ``--batch`` loops are pending or 20 keyframes after the first: whether fewer, larger loop
  updates cost less in all.

Reported: the median ms of the updates that add a loop and of the others by quarter of the
keyframes, the mean update ms per keyframe by quarter, and the total seconds. Measurements
(the loops' relative poses) come from the run's optimised poses, so that every loop agrees
with the estimate: the cost measured is the solver's, not the loops' disagreement.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import gtsam
import numpy as np
from bench_json import write_results
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
LATEST_PASS_RADIUS_M = 3.0
LATEST_PASS_MIN_GAP = 150  # keyframes: an earlier pass, not the stretch just driven
BATCH_MAX_KEYFRAMES = 20


def _x(i: int) -> int:
    return gtsam.symbol("x", i)


def replay(graph: dict, mode: str, batch: int) -> dict:
    poses = {n["id"]: np.array(n["T_world_node"]) for n in graph["nodes"]}
    count = len(poses)
    positions = np.stack([poses[i][:3, 3] for i in range(count)])
    odometry = {e["to"]: e for e in graph["edges"] if e["kind"] == "odometry"}
    loops = {e["to"]: e for e in graph["edges"] if e["kind"] == "loop" and e["accepted"]}
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(0.1)
    isam = gtsam.ISAM2(params)
    update_ms = np.zeros(count)
    reach: list[int] = []
    factors, values, pending, held = gtsam.NonlinearFactorGraph(), gtsam.Values(), 0, 0
    for k in range(count):
        if k == 0:
            factors.add(gtsam.PriorFactorPose3(_x(0), gtsam.Pose3(poses[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
        else:
            edge = odometry[k]
            factors.add(gtsam.BetweenFactorPose3(_x(k - 1), _x(k), gtsam.Pose3(np.array(edge["T_from_to"])),
                                                 gtsam.noiseModel.Gaussian.Information(
                                                     np.array(edge["information_rot_trans"]))))
        values.insert(_x(k), gtsam.Pose3(poses[k]))
        if k in loops:
            edge, old = loops[k], loops[k]["from"]
            if mode == "latest pass":
                near = np.flatnonzero(np.linalg.norm(positions[: max(k - LATEST_PASS_MIN_GAP, 0)] - positions[k],
                                                     axis=1) < LATEST_PASS_RADIUS_M)
                old = int(near.max()) if near.size else old
            reach.append(k - old)
            factors.add(gtsam.BetweenFactorPose3(_x(old), _x(k), gtsam.Pose3(np.linalg.inv(poses[old]) @ poses[k]),
                                                 gtsam.noiseModel.Gaussian.Information(
                                                     np.array(edge["information_rot_trans"]))))
            pending += 1
        held = held + 1 if pending else 0
        if mode == "batched" and pending and pending < batch and held < BATCH_MAX_KEYFRAMES and k < count - 1:
            continue
        started = time.perf_counter()
        isam.update(factors, values)
        update_ms[k] = 1e3 * (time.perf_counter() - started)
        factors, values, pending, held = gtsam.NonlinearFactorGraph(), gtsam.Values(), 0, 0
    closing = np.zeros(count, dtype=bool)
    closing[list(loops)] = True
    quarters = np.array_split(np.arange(count), 4)
    updated = update_ms > 0

    def median(chosen: np.ndarray) -> float:  # keyframe indices
        return float(np.median(update_ms[chosen])) if chosen.size else float("nan")

    return {"mode": mode, "keyframes": count, "loops": len(loops),
            "loop_reach_keyframes_median": float(np.median(reach)) if reach else None,
            "loop_update_ms_quarters": [median(q[closing[q] & updated[q]]) for q in quarters],
            "other_update_ms_quarters": [median(q[~closing[q] & updated[q]]) for q in quarters],
            "ms_per_keyframe_quarters": [float(update_ms[q].mean()) for q in quarters],
            "total_s": float(update_ms.sum() / 1e3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a finished run directory (its graph.json)")
    parser.add_argument("--batch", type=int, default=4, help="loops per update in the batched way")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    graph_path = args.run_dir / "graph.json"
    if not graph_path.is_file():
        sys.exit(f"{graph_path}: no graph.json (not a finished run directory)")
    graph = json.loads(graph_path.read_text())
    rows = [replay(graph, mode, args.batch) for mode in ("as run", "latest pass", "batched")]
    table = Table(title=f"loop updates replayed from {args.run_dir} (poses only, this machine)")
    for column in ("way", "loop reach (keyframes, median)", "loop update ms by quarter (median)",
                   "other updates ms by quarter (median)", "update ms per keyframe by quarter (mean)", "total s"):
        table.add_column(column)
    for r in rows:
        table.add_row(r["mode"] + (f" ({args.batch})" if r["mode"] == "batched" else ""),
                      f"{r['loop_reach_keyframes_median'] or float('nan'):.0f}",
                      " ".join(f"{v:.1f}" for v in r["loop_update_ms_quarters"]),
                      " ".join(f"{v:.2f}" for v in r["other_update_ms_quarters"]),
                      " ".join(f"{v:.2f}" for v in r["ms_per_keyframe_quarters"]), f"{r['total_s']:.1f}")
    Console(width=200).print(table)
    path = write_results(args.out, "loop_replay", {"command": "bench/loop_replay.py " + " ".join(sys.argv[1:]),
                                                   "run_dir": str(args.run_dir), "rows": rows})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
