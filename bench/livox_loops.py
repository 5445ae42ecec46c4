"""Loop closure on the real Livox loop (livox preset): every accepted loop's relative pose
against the reference's and against our own odometry, which part of the run it joins, and the
ATE with and without the pose graph. Prints a table, writes JSON.

    python bench/livox_loops.py [--out bench/results]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
from bench_json import write_results
from rich.console import Console
from rich.table import Table
from scipy.spatial.transform import Rotation

from slam_app.config import load_config
from slam_app.datasets import open_dataset
from slam_app.pipelines.lidar import run_mapping
from slam_app.session import RunDirectory, load_run

REPO = Path(__file__).resolve().parents[1]
FOLDER = REPO.parent / "shared" / "data" / "livox_avia_hku_loop"


def _difference(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    error = np.linalg.inv(T_a) @ T_b
    return float(np.linalg.norm(error[:3, 3])), float(np.degrees(Rotation.from_matrix(error[:3, :3]).magnitude()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    config = load_config(preset="livox")
    config.dataset.gt_path = str(FOLDER / "optimized_poses.txt")
    dataset = open_dataset(FOLDER, config.dataset)
    reference = dataset.ground_truth
    with tempfile.TemporaryDirectory() as tmp:
        run = RunDirectory.create(Path(tmp) / "livox")
        metrics = run_mapping(dataset, config, run)
        graph = json.loads((run.path / "graph.json").read_text())
        odometry = {k["id"]: np.array(k["T_world_lidar_odometry"]) for k in load_run(run.path).keyframes}
    stamps = {n["id"]: n["stamp"] for n in graph["nodes"]}
    t0, t1 = min(stamps.values()), max(stamps.values())

    def reference_pose(stamp: float) -> np.ndarray:
        return reference.poses[int(np.argmin(np.abs(reference.stamps - stamp)))]

    loops = []
    for edge in graph["edges"]:
        if edge["kind"] != "loop" or not edge["accepted"]:
            continue
        i, j, T = edge["from"], edge["to"], np.array(edge["T_from_to"])
        T_ref = np.linalg.inv(reference_pose(stamps[i])) @ reference_pose(stamps[j])
        m_ref, deg_ref = _difference(T_ref, T)
        m_odo, deg_odo = _difference(np.linalg.inv(odometry[i]) @ odometry[j], T)
        loops.append({"from": i, "to": j, "fraction_from": (stamps[i] - t0) / (t1 - t0),
                      "fraction_to": (stamps[j] - t0) / (t1 - t0), "vs_reference_m": m_ref,
                      "vs_reference_deg": deg_ref, "vs_odometry_m": m_odo, "vs_odometry_deg": deg_odo,
                      "fitness": edge["details"]["fitness"], "inlier_rmse_m": edge["details"]["inlier_rmse"]})
    # the odometry's attitude against the reference per keyframe (first poses aligned): where it fails
    T_align = reference_pose(stamps[0]) @ np.linalg.inv(odometry[0])
    attitude = np.array([_difference(reference_pose(stamps[k]), T_align @ odometry[k])[1] for k in sorted(odometry)])
    bad = np.flatnonzero(attitude > 5.0)
    excursion = {"max_attitude_error_deg": float(attitude.max()), "at_keyframe": int(np.argmax(attitude)),
                 "keyframes_over_5deg": [int(bad.min()), int(bad.max())] if bad.size else None}
    table = Table(title="livox_avia_hku_loop, livox preset: accepted loops")
    for column in ("loop", "run fraction", "vs reference", "vs odometry", "fitness", "rmse m"):
        table.add_column(column)
    for loop in loops:
        table.add_row(f"{loop['from']} -> {loop['to']}", f"{loop['fraction_from']:.2f} -> {loop['fraction_to']:.2f}",
                      f"{loop['vs_reference_m']:.2f} m / {loop['vs_reference_deg']:.2f} deg",
                      f"{loop['vs_odometry_m']:.2f} m / {loop['vs_odometry_deg']:.2f} deg",
                      f"{loop['fitness']:.2f}", f"{loop['inlier_rmse_m']:.3f}")
    console = Console()
    console.print(table)
    summary = {"loops": metrics["loops"], "ate_rmse_m": metrics["evaluation"]["ate"]["rmse"],
               "ate_rmse_odometry_m": metrics["evaluation_odometry"]["ate"]["rmse"],
               "start_to_end_loops": sum(1 for loop in loops if loop["fraction_from"] <= 0.15
                                         and loop["fraction_to"] >= 0.85),
               "loops_within_0.5m_2deg": sum(1 for loop in loops if loop["vs_reference_m"] <= 0.5
                                             and loop["vs_reference_deg"] <= 2.0),
               "odometry_excursion": excursion}
    console.print(f"ATE {summary['ate_rmse_m']:.4f} m (odometry only {summary['ate_rmse_odometry_m']:.4f} m); "
                  f"{len(loops)} accepted, {summary['start_to_end_loops']} join the first and last 15 %, "
                  f"{summary['loops_within_0.5m_2deg']} within 0.5 m / 2 deg of the reference")
    if bad.size:
        console.print(f"odometry attitude vs reference: max {excursion['max_attitude_error_deg']:.1f} deg at keyframe "
                      f"{excursion['at_keyframe']}; over 5 deg from keyframe {bad.min()} to {bad.max()} "
                      f"({bad.size} keyframes)")
    out = write_results(args.out, "livox_loops", {"summary": summary, "loops": loops})
    console.print(f"wrote {out}")


if __name__ == "__main__":
    main()
