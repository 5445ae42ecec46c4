"""Are the lidar pose-graph edges' information matrices consistent with their real errors?

Runs lidar-only mapping (loops on, IMU factors off) on the simulated sequence (exact truth), on
kitti_hdl64_101 (KITTI GT) and on livox_avia_hku_loop (its reference is a SLAM estimate: expect
higher), then for every odometry and loop edge takes the residual ``Log(Z^-1 T_i^-1 T_j)``
against the reference poses and its chi-square ``r^T I r`` (6 on average if the information is
right). Information scales with
``effective_points``, so ``effective_points * 6 / mean chi-square`` is the value that makes a
kind of edge consistent. Mean and a 95 % trimmed mean are both given (a few edges, such as a
verified loop GNC then rejects, are outliers on their own). A second table lists every loop
that passed verification against the reference, kept or dropped by GNC. Prints the tables,
writes JSON.

    python bench/edge_consistency.py [--duration 95] [--data sim kitti livox] [--loop-effective-points N]
                                     [--odometry-effective-points N] [--out bench/results]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import gtsam
import numpy as np
from bench_json import write_results
from rich.console import Console
from rich.table import Table

from slam_app.config import load_config
from slam_app.datasets import open_dataset
from slam_app.pipelines.lidar import run_mapping
from slam_app.session import RunDirectory
from slam_app.sim.sequence import SimConfig, cached_sequence
from slam_app.trajectory import read_tum

REPO = Path(__file__).resolve().parents[1]


def edge_residuals(graph: dict, reference_stamps: np.ndarray, reference_poses: np.ndarray, kind: str,
                   accepted_only: bool = True) -> list[dict]:
    """Each edge of ``kind`` (only those in the optimised graph unless ``accepted_only`` is
    False) against the reference poses (same stamps): its chi-square, translation error (m),
    rotation error (deg), and whether the graph kept it."""
    stamp = {node["id"]: node["stamp"] for node in graph["nodes"]}

    def pose(node_id: int) -> np.ndarray:
        i = int(np.argmin(np.abs(reference_stamps - stamp[node_id])))
        if abs(reference_stamps[i] - stamp[node_id]) > 1e-3:
            raise ValueError(f"no reference pose at node {node_id}")
        return reference_poses[i]

    out = []
    for edge in graph["edges"]:
        if edge["kind"] != kind or (accepted_only and not edge["accepted"]):
            continue
        Z, information = np.array(edge["T_from_to"]), np.array(edge["information_rot_trans"])
        truth = np.linalg.inv(pose(edge["from"])) @ pose(edge["to"])
        r = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(Z) @ truth))
        out.append({"from": edge["from"], "to": edge["to"], "chi2": float(r @ information @ r),
                    "translation_error_m": float(np.linalg.norm(r[3:])),
                    "rotation_error_deg": float(np.degrees(np.linalg.norm(r[:3]))), "kept": bool(edge["accepted"]),
                    "verified": edge.get("details", {}).get("reason", "ok") == "ok"})
    return out


def edge_chi2(graph: dict, reference_stamps: np.ndarray, reference_poses: np.ndarray, kind: str) -> np.ndarray:
    """Chi-square of each accepted edge of ``kind`` against the reference poses (same stamps)."""
    return np.array([e["chi2"] for e in edge_residuals(graph, reference_stamps, reference_poses, kind)])


def trimmed_mean(values: np.ndarray, keep: float = 0.95) -> float:
    values = np.sort(values)
    return float(values[: max(1, int(round(keep * len(values))))].mean())


DATA = REPO.parent / "shared" / "data"


def recording(name: str, duration: float):
    """(dataset path, preset, ground truth file) for a name: sim (the simulator's exact truth),
    kitti (kitti_hdl64_101 against the KITTI GT), livox (livox_avia_hku_loop against its
    reference, itself a SLAM estimate)."""
    if name == "sim":
        return cached_sequence(SimConfig(duration_s=duration)) / "lidar", None, None
    if name == "kitti":
        return DATA / "kitti_hdl64_101", None, None
    return DATA / "livox_avia_hku_loop", "livox", DATA / "livox_avia_hku_loop" / "optimized_poses.txt"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=SimConfig().duration_s, help="s of simulated drive")
    parser.add_argument("--data", nargs="*", default=["sim", "kitti", "livox"], choices=["sim", "kitti", "livox"])
    parser.add_argument("--loop-effective-points", type=float, default=None, help="loop.effective_points to try")
    parser.add_argument("--odometry-effective-points", type=float, default=None,
                        help="graph.lidar_only.odometry_effective_points to try")
    parser.add_argument("--gnc-inlier-probability", type=float, default=None, help="graph.gnc_inlier_probability")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    table = Table(title="edge chi-square against the reference (6 if the information is consistent)")
    for column in ("data", "edges", "n", "effective_points", "chi2 mean", "chi2 median", "chi2 95% trimmed mean",
                   "consistent effective_points", "ATE m", "loops verified / kept by GNC"):
        table.add_column(column)
    results = {}
    for name in args.data:
        path, preset, gt = recording(name, args.duration)
        config = load_config(preset=preset)
        config.graph.imu_factors = False  # the lidar's own edges
        if args.loop_effective_points is not None:
            config.loop.effective_points = args.loop_effective_points
        if args.gnc_inlier_probability is not None:
            config.graph.gnc_inlier_probability = args.gnc_inlier_probability
        if args.odometry_effective_points is not None:
            config.graph.lidar_only.odometry_effective_points = args.odometry_effective_points
        if gt is not None:
            config.dataset.gt_path = str(gt)
        scale = {"odometry": config.graph.lidar_only.odometry_effective_points or config.loop.effective_points,
                 "loop": config.loop.effective_points}
        with tempfile.TemporaryDirectory() as tmp:
            run = RunDirectory.create(Path(tmp) / "run")
            metrics = run_mapping(open_dataset(path, config.dataset), config, run)
            graph = json.loads((run.path / "graph.json").read_text())
            reference = read_tum(run.path / "groundtruth_tum.txt")
        ate = metrics["evaluation"]["ate"]["rmse"]
        loop_edges = sum(1 for e in graph["edges"] if e["kind"] == "loop" and e["accepted"])
        results[name] = {"dataset": str(path), "ate_rmse_m": ate, "loops_verified": metrics["loops"]["accepted"],
                         "loops_in_graph": loop_edges}
        results[name]["loops"] = edge_residuals(graph, reference.stamps, reference.poses, "loop", accepted_only=False)
        for kind in ("odometry", "loop"):
            chi2 = edge_chi2(graph, reference.stamps, reference.poses, kind)
            if chi2.size == 0:
                continue
            trimmed = trimmed_mean(chi2)
            r = {"edges": int(chi2.size), "chi2_mean": float(chi2.mean()), "chi2_median": float(np.median(chi2)),
                 "chi2_trimmed_mean": trimmed, "effective_points_used": scale[kind],
                 "consistent_effective_points": scale[kind] * 6.0 / trimmed}
            results[name][kind] = r
            table.add_row(name, kind, str(r["edges"]), f"{scale[kind]:g}", f"{r['chi2_mean']:.2f}",
                          f"{r['chi2_median']:.2f}", f"{r['chi2_trimmed_mean']:.2f}",
                          f"{r['consistent_effective_points']:.0f}", f"{ate:.4f}",
                          f"{metrics['loops']['accepted']} / {loop_edges}")
    Console().print(table)
    loops = Table(title="loops that passed verification, against the reference (dropped = rejected by GNC)")
    for column in ("data", "from -> to", "translation error m", "rotation error deg", "chi2", "GNC"):
        loops.add_column(column)
    for name, r in results.items():
        for e in (e for e in r["loops"] if e["verified"]):
            loops.add_row(name, f"{e['from']} -> {e['to']}", f"{e['translation_error_m']:.3f}",
                          f"{e['rotation_error_deg']:.2f}", f"{e['chi2']:.1f}", "kept" if e["kept"] else "dropped")
    Console().print(loops)
    out = write_results(args.out, "edge_consistency", {"duration_s": args.duration, "results": results})
    Console().print(f"wrote {out}")


if __name__ == "__main__":
    main()
