"""`slam-app localize` and `slam-app merge` on real data and on the simulator, one table.

    python bench/localize_merge.py [--only kitti livox sim] [--out bench/results]

kitti (kitti_hdl64_101 = KITTI 00 frames 0-100, default config):
- map scans 0-70; localise scans 30-100 with half of each scan's points dropped (seeded), from
  the identity guess, with --global from scan 50, and with --extend. "RMSE vs map run": the
  localised positions of scans 30-70 against the mapping run's own poses of the same scans, in
  the map's frame, no alignment. The --extend row: SE3 ATE of the whole trajectory against the
  reference beside the single run's (all 101 scans mapped at once).
- merge: sessions 0-60 and 40-100 (each from its own origin); SE3 ATE of the merged trajectory
  against the reference beside the single run's.
livox (livox_avia_hku_loop, livox preset): map all 314 scans; localise every 2nd scan from scan
150, half of each scan's points dropped, --global, with the preset's voxel (1 m), the same with
localize.local_search_step_m 0 (no coordinate search after a poor motion guess), and with
lidar.kiss.mapping.voxel_size 0.5. "floor": each of those scans registered against the map from
the mapping run's own pose: how far the map itself moves it (that registration's spread from
the reference; the localiser, which ends each scan at the pose whose points lie closest to the
map's, can go below it), and the share of those scans that, started 0.5 m to the side, are not
pulled back by that registration alone.
sim (the simulator's town, 64 beams, lidar + IMU): drive 1 = the demo's 95 s; drive 2 = another
noise seed in the same town, starting half a lap later and going the other way round, 40 s,
localised with --global against the exact truth (in the map's frame: raw, and after the map
run's own SE3 alignment to the truth, which removes the map's error); merge of the two drives:
both drives against the exact truth in drive 1's frame, and the merged ATE (drive 1's scans,
SE3) beside drive 1 mapped alone.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("SLAM_APP_DATA", REPO.parent / "shared" / "data"))


def cli(*args) -> float:
    t0 = time.perf_counter()
    result = subprocess.run([sys.executable, "-m", "slam_app.cli", *map(str, args)], capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"slam-app {' '.join(map(str, args))}: {result.stderr[-2000:]}")
    return time.perf_counter() - t0


def metrics(run: Path) -> dict:
    return json.loads((run / "metrics.json").read_text())


def rmse_against_run(run: Path, out: Path, stamps: np.ndarray | None = None) -> tuple[float, int]:
    """Localised positions against the map run's own poses of the same scans (same stamps)."""
    from slam_app.trajectory import read_tum

    mapped, localised = read_tum(run / "trajectory_tum.txt"), read_tum(out / "trajectory_tum.txt")
    index = {round(float(s), 6): T for s, T in zip(mapped.stamps, mapped.poses)}
    statuses = {round(s["stamp"], 6): s["status"] for s in json.loads((out / "localization.json").read_text())["scans"]}
    errors = [np.linalg.norm(T[:3, 3] - index[round(float(s), 6)][:3, 3]) for s, T in zip(localised.stamps,
                                                                                        localised.poses)
              if round(float(s), 6) in index and statuses[round(float(s), 6)] == "localised"
              and (stamps is None or round(float(s), 6) in stamps)]
    return (float(np.sqrt(np.mean(np.square(errors)))) if errors else float("nan")), len(errors)


def status_counts(out: Path) -> dict:
    return metrics(out)["localization"]["status_counts"]


def row(data: str, case: str, **values) -> dict:
    return {"data": data, "case": case, **values}


def kitti(work: Path) -> list[dict]:
    from slam_app.datasets.derived import derive_scan_folder

    scans = DATA / "kitti_hdl64_101"
    rows = []
    single, map_0_70 = work / "kitti_single", work / "kitti_map_0_70"
    cli("map", scans, "--out", single)
    cli("map", scans, "--out", map_0_70, "--max-frames", 71)
    single_ate = metrics(single)["evaluation"]["ate"]["rmse"]
    half = derive_scan_folder(scans, work / "kitti_30_100_half", range(30, 101), drop_fraction=0.5, seed=7)
    stamps = np.loadtxt(half / "times.txt")
    inside = {round(float(s), 6) for s in stamps[:41]}
    for case, extra in (("identity guess", []), ("--global from scan 50", ["--global", "--start", 20]),
                        ("--extend", ["--extend"])):
        out = work / f"kitti_loc_{len(rows)}"
        wall = cli("localize", map_0_70, half, "--out", out, *extra)
        m = metrics(out)
        rmse, n = rmse_against_run(map_0_70, out, inside)
        counts = status_counts(out)
        values = {"rmse_vs_map_run_m": rmse, "scans_compared": n, "status": counts,
                  "scans_until_localised": m["localization"]["scans_until_localised"],
                  "scans_per_s": m["scans_per_s"], "wall_s": wall}
        if case == "--extend":
            values.update({"ate_m": m["evaluation"]["ate"]["rmse"], "single_run_ate_m": single_ate})
        rows.append(row("kitti", case, **values))
    out = work / "kitti_loc_full"
    wall = cli("localize", map_0_70, scans, "--out", out, "--start", 30)
    rmse, n = rmse_against_run(map_0_70, out)
    m = metrics(out)
    rows.append(row("kitti", "all points, scans 30-100 (speed)", rmse_vs_map_run_m=rmse, scans_compared=n,
                    status=status_counts(out), scans_until_localised=m["localization"]["scans_until_localised"],
                    scans_per_s=m["scans_per_s"], wall_s=wall))
    a, b, merged = work / "kitti_a", work / "kitti_b", work / "kitti_merged"
    cli("map", scans, "--out", a, "--max-frames", 61)
    cli("map", scans, "--out", b, "--start", 40)
    wall = cli("merge", a, b, "--out", merged)
    m = metrics(merged)
    rows.append(row("kitti", "merge 0-60 + 40-100", ate_m=m["evaluation"]["ate"]["rmse"], single_run_ate_m=single_ate,
                    inter_session=m["inter_session"], wall_s=wall))
    return rows


def registration_floor(map_run: Path, scans: Path, indices: list[int], voxel: float) -> tuple[float, float]:
    """Each scan registered against the map from the mapping run's own pose (the localiser's
    registration, point-to-point at the voxel): RMSE of how far it moves; and the share of the
    scans that, started 0.5 m to the side of that pose, stay more than 0.25 m away from where
    they went from the pose itself (the map does not tell the two apart)."""
    from kiss_icp.registration import Registration
    from kiss_icp.voxelization import voxel_down_sample

    from slam_app.config import load_config
    from slam_app.datasets import open_dataset
    from slam_app.pipelines.localize import read_map_run
    from slam_app.session import load_run

    prior = read_map_run(map_run).prior
    from kiss_icp.mapping import VoxelHashMap

    voxels = VoxelHashMap(voxel, 1e9, 20)
    for T, scan in zip(prior.T_world_lidar, prior.scans):
        voxels.add_points(scan @ T[:3, :3].T + T[:3, 3])
    registration = Registration(500, 1e-4, 0)
    poses = load_run(map_run).trajectory.poses
    dataset = open_dataset(scans, load_config().dataset)
    def register(source: np.ndarray, T: np.ndarray) -> np.ndarray:
        for distance in (2.0, 1.0, voxel):
            T = np.asarray(registration.align_points_to_map(source, voxels, T, distance, distance / 3))
        return T

    moved, stays = [], []
    side = np.eye(4)
    side[1, 3] = 0.5
    for index in indices:
        scan = next(iter(dataset.stream(index, 1)))
        source = voxel_down_sample(scan.points, 1.5 * voxel)
        T = register(source, poses[index])
        moved.append(np.linalg.norm(T[:3, 3] - poses[index][:3, 3]))
        stays.append(np.linalg.norm(register(source, poses[index] @ side)[:3, 3] - T[:3, 3]) > 0.25)
    return float(np.sqrt(np.mean(np.square(moved)))), float(np.mean(stays))


def livox(work: Path) -> list[dict]:
    from slam_app.datasets.derived import derive_scan_folder

    scans = DATA / "livox_avia_hku_loop"
    map_run = work / "livox_map"
    cli("map", scans, "--out", map_run, "--preset", "livox", "--gt", scans / "optimized_poses.txt")
    indices = list(range(150, 314, 2))
    half = derive_scan_folder(scans, work / "livox_half", indices, drop_fraction=0.5, seed=7,
                              poses_file="optimized_poses.txt")
    rows = []
    cases = (("voxel 1.0 m", 1.0, ""), ("voxel 1.0 m, local search off", 1.0, "localize:\n  local_search_step_m: 0\n"),
             ("voxel 0.5 m", 0.5, "lidar:\n  kiss:\n    mapping:\n      voxel_size: 0.5\n"))
    for number, (case, voxel, yaml) in enumerate(cases):
        extra = []
        if yaml:
            config = work / f"livox_case_{number}.yaml"
            config.write_text(yaml)
            extra = ["--config", config]
        out = work / f"livox_loc_{number}"
        wall = cli("localize", map_run, half, "--out", out, "--global", *extra)
        rmse, n = rmse_against_run(map_run, out)
        m = metrics(out)
        floor, ambiguous = registration_floor(map_run, scans, indices, voxel)
        rows.append(row("livox", f"every 2nd scan from 150, --global, {case}",
                        rmse_vs_map_run_m=rmse, scans_compared=n, floor_m=floor,
                        side_start_not_pulled_back=ambiguous, status=status_counts(out),
                        scans_until_localised=m["localization"]["scans_until_localised"],
                        scans_per_s=m["scans_per_s"], wall_s=wall))
    return rows


def sim(work: Path) -> list[dict]:
    from slam_app.sim.sequence import SimConfig, cached_sequence
    from slam_app.sim.world import RoadLoop
    from slam_app.trajectory import read_tum

    first = SimConfig()
    second = SimConfig(seed=1, world_seed=0, duration_s=40.0, road=RoadLoop(start_s=40.0, direction=-1))
    drive_1, drive_2 = cached_sequence(first), cached_sequence(second)
    map_1, map_2 = work / "sim_map_1", work / "sim_map_2"
    cli("map", drive_1, "--out", map_1)
    out = work / "sim_loc"
    wall = cli("localize", map_1, drive_2, "--out", out, "--global")
    localised = read_tum(out / "trajectory_tum.txt")
    T_world_map = first.road.T_world_body(np.array([0.0]))[0] @ first.T_body_lidar()
    truth = np.linalg.inv(T_world_map) @ second.road.T_world_body(localised.stamps) @ second.T_body_lidar()
    A = np.asarray(metrics(map_1)["evaluation"]["ate"]["T_reference_estimate"])
    raw = np.linalg.norm(truth[:, :3, 3] - localised.poses[:, :3, 3], axis=1)
    aligned = np.linalg.norm(truth[:, :3, 3] - (A @ localised.poses)[:, :3, 3], axis=1)
    m = metrics(out)
    rows = [row("sim", "drive 2 (other seed, half a lap on, reversed) in drive 1's map, --global",
                rmse_vs_truth_m=float(np.sqrt(np.mean(raw**2))),
                rmse_vs_truth_after_map_alignment_m=float(np.sqrt(np.mean(aligned**2))),
                map_run_ate_m=metrics(map_1)["evaluation"]["ate"]["rmse"], status=status_counts(out),
                scans_until_localised=m["localization"]["scans_until_localised"], scans_per_s=m["scans_per_s"],
                wall_s=wall)]
    cli("map", drive_2, "--out", map_2)
    merged = work / "sim_merged"
    wall = cli("merge", map_1, map_2, "--out", merged)
    graph = json.loads((merged / "graph.json").read_text())
    first_node = np.asarray(graph["nodes"][0]["T_world_node"])
    index = json.loads((map_1 / "keyframes" / "index.json").read_text())
    own_first = np.asarray(index["keyframes"][0]["T_world_lidar"])
    b = read_tum(merged / "trajectory_session_b_tum.txt")
    truth_b = np.linalg.inv(T_world_map) @ second.road.T_world_body(b.stamps) @ second.T_body_lidar()
    error_b = np.linalg.norm(truth_b[:, :3, 3] - b.poses[:, :3, 3], axis=1)
    a = read_tum(merged / "trajectory_session_a_tum.txt")
    truth_a = np.linalg.inv(T_world_map) @ first.road.T_world_body(a.stamps) @ first.T_body_lidar()
    error_a = np.linalg.norm(truth_a[:, :3, 3] - a.poses[:, :3, 3], axis=1)
    alone = read_tum(map_1 / "trajectory_tum.txt")
    error_alone = np.linalg.norm(truth_a[:, :3, 3] - alone.poses[:, :3, 3], axis=1)
    m = metrics(merged)
    rows.append(row("sim", "merge drive 1 + drive 2", inter_session=m["inter_session"],
                    first_frame_kept_m=float(np.linalg.norm(first_node[:3, 3] - own_first[:3, 3])),
                    drive_2_rmse_vs_truth_m=float(np.sqrt(np.mean(error_b**2))),
                    drive_1_rmse_vs_truth_m=float(np.sqrt(np.mean(error_a**2))),
                    drive_1_alone_rmse_vs_truth_m=float(np.sqrt(np.mean(error_alone**2))),
                    ate_m=m["evaluation"]["ate"]["rmse"], single_run_ate_m=metrics(map_1)["evaluation"]["ate"]["rmse"],
                    drive_2_alone_ate_m=metrics(map_2)["evaluation"]["ate"]["rmse"], wall_s=wall))
    return rows


def fmt(value, spec: str = ".3f") -> str:
    return "-" if value is None else (format(value, spec) if isinstance(value, float) else str(value))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", choices=["kitti", "livox", "sim"], default=["kitti", "livox", "sim"])
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.only:
            rows += {"kitti": kitti, "livox": livox, "sim": sim}[name](Path(tmp))
    table = Table(title="localize / merge (one run, this machine)")
    for column in ("data", "case", "RMSE m", "reference", "floor m (0.5 m aside stays)", "ATE m (single run)",
                   "statuses",
                   "scans to localise", "scans/s", "wall s"):
        table.add_column(column)
    for r in rows:
        if "rmse_vs_map_run_m" in r:
            rmse, reference = fmt(r["rmse_vs_map_run_m"]), f"map run's poses ({r['scans_compared']} scans)"
        elif "rmse_vs_truth_m" in r:
            rmse = f"{r['rmse_vs_truth_m']:.3f} / {r['rmse_vs_truth_after_map_alignment_m']:.3f}"
            reference = f"exact truth raw / after the map's alignment (map ATE {r['map_run_ate_m']:.3f})"
        elif "drive_2_rmse_vs_truth_m" in r:
            rmse = f"{r['drive_1_rmse_vs_truth_m']:.3f} / {r['drive_2_rmse_vs_truth_m']:.3f}"
            reference = (f"exact truth, drive 1 / 2 in drive 1's frame, no alignment (drive 1 alone "
                         f"{r['drive_1_alone_rmse_vs_truth_m']:.3f}); first pose moved {r['first_frame_kept_m']:.1e} m")
        else:
            rmse, reference = "-", "-"
        ate = f"{r['ate_m']:.4f} ({r['single_run_ate_m']:.4f})" if "ate_m" in r else "-"
        statuses = ", ".join(f"{n} {k}" for k, n in r["status"].items()) if "status" in r else \
            f"{r['inter_session']['accepted']} inter-session, {r['inter_session']['kept_by_gnc']} kept"
        floor = "-" if "floor_m" not in r else f"{r['floor_m']:.3f} ({100 * r['side_start_not_pulled_back']:.0f}%)"
        table.add_row(r["data"], r["case"], rmse, reference, floor, ate, statuses,
                      fmt(r.get("scans_until_localised")), fmt(r.get("scans_per_s"), ".1f"), fmt(r["wall_s"], ".1f"))
    Console(width=240).print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S")
    path = args.out / f"localize_merge_{stamp}.json"
    path.write_text(json.dumps({"command": " ".join(sys.argv), "rows": rows}, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
