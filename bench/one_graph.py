"""Lidar, IMU and stereo camera in one pose graph: real KITTI 00 (frames 14-100, where the IMU
has no gap) against the official GT in the lidar frame, and the simulator with the lidar stopped
for 3 s.

    python bench/one_graph.py [--out bench/results] [--part kitti|sim|tunnel|all]

KITTI rows: the lidar alone; lidar + IMU (IMU deskewing and IMU factors); the stereo camera
alone, as VO (the run's own ``camera_vo_tum.txt``: the vision-only smoother whose motion becomes
the camera edges) and as VIO (``bench/vio_kitti_stereo.py``'s calibrated stereo VIO, from frame
17, the first the IMU covers); lidar (+ IMU) + a camera edge for every keyframe step; and the
defaults (``graph.camera.edges: weak_lidar``: camera edges only where the lidar holds a step
weakly). The mapping rows are ``slam-app map examples/kitti00_lidar_imu_stereo.yaml --start 14``
with the kitti preset's per-point times (constant-velocity deskewing), no GPS, and the IMU's
gravity window at 5 s (8.6 s of IMU here, under the default 10 s).

KITTI columns: SE3 and Sim3 ATE (and the Sim3 scale: the factor that stretches the estimate onto
the GT), RPE over one frame (translation, rotation), and ``camera - lidar``: the camera edges
against the same steps' lidar odometry edges, with no reference: the RMS of their rotation
difference per axis (lidar frame: x forward, y left, z up) and the mean NEES per degree of
freedom of the difference under the two edges' own covariances (1 where the information is
right).

Simulator rows (``SimConfig(duration_s=30, lidar_blackout_s=(15, 18))``: no scans from 15 to 18 s,
every other sensor and random draw as without it; and the same drive without the blackout):
SE3 ATE, the aligned position error of the first pose after the blackout, the error of the
motion across it, the keyframe steps the run found weak (reason, worst-held direction), the
scans whose registration started from the camera's motion, and (without the blackout) per edge
kind the mean NEES per degree of freedom of the exact truth's relative motion under the edges'
information. And the same 30 s with the IMU stopped over those 3 s instead
(``SimConfig(imu_gap_s=(15, 18))``), lidar + IMU and the one graph: the error after the gap and
the keyframe steps the run lists as without IMU factor (``metrics.json graph.imu_gap_keyframes``).

Tunnel rows (``tunnel_drive()``: the simulator's stadium road, 10 s on its half circle and then a
170 m featureless tunnel on its straight, 21 s inside, 6 s after; exact truth): SE3 ATE over every
scan and over the keyframes (graph.json's optimised nodes, aligned on all of them), the
keyframes' error over the tunnel stretch and at its exit, how many keyframe steps inside the
tunnel the run found degenerate, and how close the worst-held direction it reported is to the
step's true direction of travel (the tunnel's axis): the smallest |cos| over the degenerate steps.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import gtsam
import numpy as np
import yaml
from bench_json import results_path, write_results
from edge_consistency import edge_chi2
from kitti00_fusion import manifest_with
from rich.console import Console
from rich.table import Table
from vio_kitti_stereo import calibrated_vio, load_kitti00

from slam_app.config import load_config
from slam_app.datasets import open_dataset
from slam_app.evaluation import associate, ate, evaluate
from slam_app.pipelines.plan import create_run, plan_mapping, run_plan
from slam_app.sim.sequence import SimConfig, cached_sequence, tunnel_drive
from slam_app.trajectory import Trajectory, read_tum
from slam_app.vio.stereo_smoother import smooth_stereo

EXAMPLE = "kitti00_lidar_imu_stereo.yaml"
_BASE = {"graph.gps_factors": False, "lidar.sweep_times.enabled": True}
_NO_IMU = {"graph.imu_factors": False, "lidar.imu_deskew": False}
_IMU = {"graph.with_imu.gravity_window_s": 5.0}
_NO_CAMERA = {"graph.camera_factors": False}
_EVERY = {"graph.camera.edges": "every_keyframe"}
MAP_RUNS = [
    ("lidar only", {**_BASE, **_NO_IMU, **_NO_CAMERA}),
    ("lidar + IMU", {**_BASE, **_IMU, **_NO_CAMERA}),
    ("lidar + stereo, every keyframe", {**_BASE, **_NO_IMU, **_EVERY}),
    ("lidar + IMU + stereo, every keyframe", {**_BASE, **_IMU, **_EVERY}),
    ("lidar + IMU + stereo (one graph, defaults)", {**_BASE, **_IMU}),
]
ONE_GRAPH = "lidar + IMU + stereo (one graph, defaults)"
# the simulator: 30 s of the town loop with the lidar stopped for 3 s, and without
BLACKOUT_S = (15.0, 18.0)
SIM_RUNS = [
    ("lidar only", {**_NO_IMU, **_NO_CAMERA}),
    ("lidar + IMU", _NO_CAMERA),
    ("lidar + stereo", _NO_IMU),
    ("lidar + stereo, every keyframe", {**_NO_IMU, **_EVERY}),
    ("lidar + IMU + stereo (one graph, defaults)", {}),
]
# the same 30 s with the IMU stopped over those 3 s instead (the lidar and camera go on)
IMU_GAP_RUNS = [("lidar + IMU", _NO_CAMERA), ("lidar + IMU + stereo (one graph, defaults)", {})]
MAX_DIFF_S = 0.05  # half KITTI's frame period


def camera_against_lidar(graph: dict) -> dict:
    """The camera edges against the lidar odometry edges of the same keyframe steps."""
    odometry = {(e["from"], e["to"]): e for e in graph["edges"] if e["kind"] == "odometry"}
    differences, nees = [], []
    for edge in graph["edges"]:
        lidar = odometry.get((edge["from"], edge["to"])) if edge["kind"] == "camera" else None
        if lidar is None:
            continue
        T_lidar_camera = np.linalg.inv(np.asarray(lidar["T_from_to"])) @ np.asarray(edge["T_from_to"])
        xi = gtsam.Pose3.Logmap(gtsam.Pose3(T_lidar_camera))
        covariance = np.linalg.inv(edge["information_rot_trans"]) + np.linalg.inv(lidar["information_rot_trans"])
        differences.append(xi)
        nees.append(float(xi @ np.linalg.solve(covariance, xi)) / 6)
    if not differences:
        return {}
    d = np.asarray(differences)
    return {"edges": len(d), "rotation_rms_mrad": (1e3 * np.sqrt((d[:, :3] ** 2).mean(axis=0))).tolist(),
            "translation_rms_mm": (1e3 * np.sqrt((d[:, 3:] ** 2).mean(axis=0))).tolist(),
            "nees_per_dof_mean": float(np.mean(nees)), "nees_per_dof_median": float(np.median(nees))}


def row(trajectory: Trajectory, reference: Trajectory) -> dict:
    result = evaluate(trajectory, reference, max_diff=MAX_DIFF_S)
    sim3 = ate(trajectory, reference, "sim3", max_diff=MAX_DIFF_S)
    return {"ate_rmse_m": result["ate"]["rmse"], "ate_sim3_rmse_m": sim3.stats.rmse, "sim3_scale": sim3.scale,
            "rpe_trans_rmse_m": result["rpe"]["translation_m"]["rmse"],
            "rpe_rot_rmse_deg": result["rpe"]["rotation_deg"]["rmse"], "poses": len(trajectory)}


def map_run(data: Path, out: Path, settings: dict, start: int = 0, preset: str | None = None) -> dict:
    """``slam-app map DATA [--start N] [--preset P]`` with ``settings`` through the library;
    metrics.json."""
    config = load_config(preset=preset, settings=settings)
    dataset = open_dataset(data, config.dataset)
    plan = plan_mapping(dataset, config, start=start)
    return run_plan(plan, dataset, create_run(data, out, plan, start=start), start=start)


def kitti_rows(folder: Path) -> dict[str, dict]:
    rows: dict[str, dict] = {}
    manifest = manifest_with(folder, EXAMPLE)
    for i, (name, settings) in enumerate(MAP_RUNS):
        out = folder / f"kitti{i}"
        metrics = map_run(manifest, out, settings, start=14)
        reference = read_tum(out / "groundtruth_tum.txt")
        rows[name] = {**row(read_tum(out / "trajectory_tum.txt"), reference),
                      "scans_per_s": metrics["scans_per_s"], "edges": metrics["graph"]["edges"],
                      "imu_factors": metrics["graph"].get("imu_factors", 0), "camera": metrics.get("camera"),
                      "camera_steps": metrics["graph"].get("camera"),
                      "weak_lidar_steps": metrics["graph"]["weak_lidar_steps"]}
        if metrics["graph"]["edges"].get("camera"):
            rows[name]["camera_vs_lidar"] = camera_against_lidar(json.loads((out / "graph.json").read_text()))
        if metrics.get("camera") is not None and "stereo VO alone" not in rows:
            timed = [segment["ms_per_keyframe"] for segment in metrics["camera"]["segments"]
                     if "ms_per_keyframe" in segment]  # a stretch too short for a VO has none
            rows["stereo VO alone"] = {**row(read_tum(out / "camera_vo_tum.txt"), reference),
                                       "ms_per_keyframe": timed[0] if timed else None}
    spec = yaml.safe_load(manifest.read_text())
    T_cam_lidar = np.linalg.inv(spec["T_imu_camera"]) @ np.asarray(spec["T_imu_lidar"])
    data = load_kitti00()
    vio_frames = [i for i, (frame, _) in enumerate(data.recording.frames)
                  if i >= data.first_imu_frame and frame <= 100]
    vo = smooth_stereo(data.recording, data.stamps, vio_frames, None, None, None).trajectory  # for the gyro
    vio = calibrated_vio(data, vio_frames, vo).result
    rows["stereo VIO alone (from frame 17)"] = {**row(vio.trajectory.transformed(None, T_cam_lidar), reference),
                                                "ms_per_keyframe": 1e3 * vio.seconds_per_keyframe}
    return rows


def blackout_errors(trajectory: Trajectory, reference: Trajectory) -> dict:
    """The SE3-aligned position error of the first pose after the blackout, and the error of
    the motion across it (the last pose before to the first after, against the reference's)."""
    result = ate(trajectory, reference, "se3", max_diff=0.01)
    errors = np.linalg.norm(result.estimate_aligned - result.reference_positions, axis=1)
    after = int(np.searchsorted(trajectory.stamps, BLACKOUT_S[1] - 1e-6))
    before = after - 1

    def at(stamp: float) -> np.ndarray:
        return reference.poses[int(np.argmin(np.abs(reference.stamps - stamp)))]

    moved = np.linalg.inv(trajectory.poses[before]) @ trajectory.poses[after]
    truth = np.linalg.inv(at(trajectory.stamps[before])) @ at(trajectory.stamps[after])
    return {"error_after_m": float(errors[after]), "step_error_m": float(np.linalg.norm(moved[:3, 3] - truth[:3, 3])),
            "gap_s": float(trajectory.stamps[after] - trajectory.stamps[before])}


def nees_against_truth(graph: dict, reference: Trajectory) -> dict[str, float]:
    """Per edge kind, the mean NEES per degree of freedom of the truth's relative motion under
    each edge's information (1 where the information is right): ``edge_chi2`` / 6."""
    kinds = sorted({edge["kind"] for edge in graph["edges"] if edge.get("accepted", True)})
    return {kind: float(np.mean(edge_chi2(graph, reference.stamps, reference.poses, kind))) / 6 for kind in kinds}


def sim_rows(folder: Path) -> dict[str, dict]:
    rows: dict[str, dict] = {}
    for label, config, runs in (("blackout", SimConfig(duration_s=30.0, lidar_blackout_s=BLACKOUT_S), SIM_RUNS),
                                ("no blackout", SimConfig(duration_s=30.0), SIM_RUNS),
                                ("IMU gap", SimConfig(duration_s=30.0, imu_gap_s=BLACKOUT_S), IMU_GAP_RUNS)):
        sequence = cached_sequence(config)
        for i, (name, settings) in enumerate(runs):
            out = folder / f"sim_{label.replace(' ', '_')}{i}"
            metrics = map_run(sequence, out, settings)
            trajectory, reference = read_tum(out / "trajectory_tum.txt"), read_tum(out / "groundtruth_tum.txt")
            entry = {"ate_rmse_m": metrics["evaluation"]["ate"]["rmse"], "edges": metrics["graph"]["edges"],
                     "weak_lidar_steps": metrics["graph"]["weak_lidar_steps"],
                     "camera_gap_guesses": metrics["odometry"]["camera_gap_guesses"]}
            if label == "blackout":
                entry.update(blackout_errors(trajectory, reference))
            elif label == "IMU gap":
                gap = metrics["graph"]["imu_gap_keyframes"]
                stamps = {node["id"]: node["stamp"] for node in json.loads((out / "graph.json").read_text())["nodes"]}
                entry.update(blackout_errors(trajectory, reference), imu_gap_keyframes=len(gap),
                             imu_gap_from_s=min(stamps[k - 1] for k in gap) if gap else None,
                             imu_gap_to_s=max(stamps[k] for k in gap) if gap else None)
            else:
                entry["nees_per_dof_against_truth"] = nees_against_truth(
                    json.loads((out / "graph.json").read_text()), reference)
            rows[f"{label}: {name}"] = entry
    return rows


TUNNEL_RUNS = [
    ("lidar only", {**_NO_IMU, **_NO_CAMERA}),
    ("lidar + IMU", _NO_CAMERA),
    ("lidar + stereo", _NO_IMU),
    ("lidar + IMU + stereo (one graph, defaults)", {}),
]


def keyframe_errors(graph: dict, reference: Trajectory) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The keyframes' ids, stamps and SE3-aligned position errors (graph.json's optimised
    nodes), for those the reference has a pose at."""
    ids = np.array([node["id"] for node in graph["nodes"]])
    stamps = np.array([node["stamp"] for node in graph["nodes"]])
    poses = np.array([node["T_world_node"] for node in graph["nodes"]])
    result = ate(Trajectory(stamps, poses), reference, "se3", max_diff=0.01)
    i, _ = associate(stamps, reference.stamps, 0.01)
    return ids[i], stamps[i], result.errors


def direction_agreement(graph: dict, weak: dict, reference: Trajectory) -> list[float]:
    """Per degenerate step, |cos| of the angle between the worst-held direction the run reported
    (keyframe k-1's frame) and the step's true direction of travel in that frame."""
    stamps = {node["id"]: node["stamp"] for node in graph["nodes"]}

    def truth(stamp: float) -> np.ndarray:
        return reference.poses[int(np.argmin(np.abs(reference.stamps - stamp)))]

    out = []
    for k, step in weak.items():
        if step["reason"] != "degenerate" or step.get("direction") is None:
            continue
        moved = (np.linalg.inv(truth(stamps[int(k) - 1])) @ truth(stamps[int(k)]))[:3, 3]
        out.append(float(abs(np.dot(step["direction"], moved)) / (np.linalg.norm(moved) + 1e-12)))
    return out


def tunnel_rows(folder: Path) -> dict:
    config, (entry_s, exit_s) = tunnel_drive()
    sequence = cached_sequence(config)
    rows: dict = {"tunnel_s": [entry_s, exit_s], "runs": {}}
    for i, (name, settings) in enumerate(TUNNEL_RUNS):
        out = folder / f"tunnel{i}"
        metrics = map_run(sequence, out, settings)
        graph, reference = json.loads((out / "graph.json").read_text()), read_tum(out / "groundtruth_tum.txt")
        ids, stamps, errors = keyframe_errors(graph, reference)
        inside = (stamps >= entry_s) & (stamps <= exit_s)
        weak = metrics["graph"]["weak_lidar_steps"]
        cosines = direction_agreement(graph, weak, reference)
        rows["runs"][name] = {
            "ate_rmse_m": metrics["evaluation"]["ate"]["rmse"],
            "keyframe_ate_m": float(np.sqrt(np.mean(errors**2))),
            "tunnel_keyframe_ate_m": float(np.sqrt(np.mean(errors[inside] ** 2))),
            "exit_error_m": float(errors[np.flatnonzero(inside)[-1]]),
            "keyframes": len(stamps), "tunnel_keyframes": int(inside.sum()),
            "tunnel_steps_degenerate": sum(weak.get(str(k), {}).get("reason") == "degenerate"
                                           for k in ids[inside]),
            "degenerate_steps": metrics["graph"]["lidar_hold"]["degenerate"],
            "direction_cos_min": min(cosines) if cosines else None,
            "edges": metrics["graph"]["edges"], "scans_per_s": metrics["scans_per_s"]}
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--part", choices=("kitti", "sim", "tunnel", "all"), default="all")
    args = parser.parse_args()
    console = Console(width=170)
    results: dict = {"checks": {}}
    path = results_path(args.out, "one_graph")
    with tempfile.TemporaryDirectory() as tmp:
        if args.part in ("kitti", "all"):
            results["kitti"] = kitti_rows(Path(tmp))
            write_results(args.out, "one_graph", results, path)  # a stopped run keeps its rows
        if args.part in ("sim", "all"):
            results["sim"] = sim_rows(Path(tmp))
            write_results(args.out, "one_graph", results, path)
        if args.part in ("tunnel", "all"):
            results["tunnel"] = tunnel_rows(Path(tmp))
            write_results(args.out, "one_graph", results, path)
    if "kitti" in results:
        rows = results["kitti"]
        order = ["lidar only", "lidar + IMU", "stereo VO alone", "stereo VIO alone (from frame 17)",
                 *[name for name, _ in MAP_RUNS[2:]]]
        table = Table(title="KITTI 00 frames 14-100: lidar, IMU and stereo camera; official GT in the lidar frame")
        for column in ("run", "ATE SE3 m", "ATE Sim3 m", "Sim3 scale", "RPE trans m", "RPE rot deg", "edges",
                       "camera - lidar rot rms mrad (x y z)", "camera - lidar NEES/dof"):
            table.add_column(column)
        for name in order:
            r = rows[name]
            versus = r.get("camera_vs_lidar") or {}
            table.add_row(name, f"{r['ate_rmse_m']:.4f}", f"{r['ate_sim3_rmse_m']:.4f}", f"{r['sim3_scale']:.4f}",
                          f"{r['rpe_trans_rmse_m']:.4f}", f"{r['rpe_rot_rmse_deg']:.4f}",
                          " ".join(f"{k} {v}" for k, v in r.get("edges", {}).items()),
                          " ".join(f"{v:.2f}" for v in versus.get("rotation_rms_mrad", [])),
                          f"{versus['nees_per_dof_mean']:.2f}" if versus else "")
        console.print(table)
        best_name = min((n for n in order if n != ONE_GRAPH), key=lambda n: rows[n]["ate_rmse_m"])
        one, best = rows[ONE_GRAPH]["ate_rmse_m"], rows[best_name]["ate_rmse_m"]
        results["checks"][f"KITTI: the one graph's SE3 ATE no worse than the best other row ({best_name})"] = \
            bool(one <= best)
    if "sim" in results:
        rows = results["sim"]
        start_s, end_s = BLACKOUT_S
        table = Table(title=f"Simulator, 30 s of the town loop, the lidar (or the IMU) stopped {start_s:g}-{end_s:g} s "
                            "(exact GT)")
        for column in ("run", "ATE SE3 m", "error after the gap m", "motion across it, error m", "edges",
                       "weak lidar steps", "camera guesses", "IMU gap keyframes (s)",
                       "edges' NEES/dof against the truth"):
            table.add_column(column)
        for name, r in rows.items():
            weak = ", ".join(f"{k}: {v['reason']} {v.get('direction') or ''}" for k, v in r["weak_lidar_steps"].items())
            gap = (f"{r['imu_gap_keyframes']} ({r['imu_gap_from_s']:.1f}-{r['imu_gap_to_s']:.1f})"
                   if r.get("imu_gap_keyframes") else "")
            table.add_row(name, f"{r['ate_rmse_m']:.4f}",
                          f"{r['error_after_m']:.3f}" if "error_after_m" in r else "",
                          f"{r['step_error_m']:.3f}" if "step_error_m" in r else "",
                          " ".join(f"{k} {v}" for k, v in r["edges"].items()), weak, str(r["camera_gap_guesses"]),
                          gap, " ".join(f"{k} {v:.2f}" for k, v in r.get("nees_per_dof_against_truth", {}).items()))
        console.print(table)
        gap_rows = [r for name, r in rows.items() if name.startswith("IMU gap: ")]
        after = {name.removeprefix("blackout: "): r["error_after_m"] for name, r in rows.items()
                 if name.startswith("blackout: ")}
        results["checks"].update({
            "sim: the one graph bridges the blackout (error after it below 0.5 m)": bool(after[ONE_GRAPH] < 0.5),
            "sim: the lidar alone fails or jumps there (error after it above 0.5 m)": bool(after["lidar only"] > 0.5),
            "sim: lidar + stereo bridges it without the IMU": bool(after["lidar + stereo"] < 0.5),
            "sim: an IMU gap of the same 3 s is carried (error after it below 0.5 m) and listed, its keyframe steps "
            "within it": bool(gap_rows) and all(
                r["error_after_m"] < 0.5 and r["imu_gap_keyframes"] > 0 and start_s - 0.5 <= r["imu_gap_from_s"]
                and r["imu_gap_to_s"] <= end_s + 0.5 for r in gap_rows)})
    if "tunnel" in results:
        entry_s, exit_s = results["tunnel"]["tunnel_s"]
        rows = results["tunnel"]["runs"]
        table = Table(title=f"Simulator, a 170 m featureless tunnel on a straight, {entry_s:g}-{exit_s:g} s (exact GT)")
        for column in ("run", "ATE SE3 m (scans)", "keyframe ATE m", "tunnel keyframes ATE m", "error at the exit m",
                       "keyframes (in the tunnel)", "tunnel steps degenerate", "direction |cos| min", "edges"):
            table.add_column(column)
        for name, r in rows.items():
            cos = r["direction_cos_min"]
            table.add_row(name, f"{r['ate_rmse_m']:.3f}", f"{r['keyframe_ate_m']:.3f}",
                          f"{r['tunnel_keyframe_ate_m']:.3f}", f"{r['exit_error_m']:.3f}",
                          f"{r['keyframes']} ({r['tunnel_keyframes']})",
                          str(r["tunnel_steps_degenerate"]), "" if cos is None else f"{cos:.4f}",
                          " ".join(f"{k} {v}" for k, v in r["edges"].items()))
        console.print(table)
        one, imu = rows[ONE_GRAPH]["tunnel_keyframe_ate_m"], rows["lidar + IMU"]["tunnel_keyframe_ate_m"]
        cosines = [r["direction_cos_min"] for r in rows.values() if r["direction_cos_min"] is not None]
        results["checks"].update({
            "tunnel: the one graph beats lidar + IMU over the tunnel keyframes": bool(one < imu),
            "tunnel: every run reports degenerate steps there, along the axis (|cos| >= cos 10 deg)": bool(
                len(cosines) == len(rows) and min(cosines) >= np.cos(np.radians(10.0)))})
    for name, ok in results["checks"].items():
        console.print(f"{'pass' if ok else 'FAIL'}: {name}")
    write_results(args.out, "one_graph", results, path)
    console.print(f"wrote {path}")


if __name__ == "__main__":
    main()
