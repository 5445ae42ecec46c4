"""VIO on real EuRoC V1_01 feature tracks + IMU (gtsam's eqvio_processed_30s.csv) against the
vicon2gt ground truth: smart factors + IMU, vision-only and IMU-only.

    python bench/vio_eqvio.py --out DIR [--keyframe-every 2]

Writes full_tum.txt, vision_only_tum.txt, imu_only_tum.txt (body = IMU frame, EuRoC time in
seconds), the full smoother as a pose graph (full_graph.json / full_graph.g2o: imu and vio edges
between keyframes) and vio_eqvio.json into DIR, prints ATE (SE3-aligned) and time per keyframe.
Initialisation: attitude and gyro bias from the static start (no ground truth is used).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gtsam
import numpy as np
from rich.console import Console
from rich.table import Table

from slam_app.config import DatasetConfig
from slam_app.datasets import open_dataset
from slam_app.datasets.tracks import read_eqvio_csv
from slam_app.evaluation import ate
from slam_app.graph.io import trajectory_graph_texts
from slam_app.imu.preintegration import combined_params, static_init
from slam_app.trajectory import Trajectory, format_tum
from slam_app.vio.estimator import CameraRig, VioEstimator, VioOptions

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"


def run(recording, noise, options: VioOptions) -> tuple[Trajectory, float, VioEstimator]:
    imu = recording.imu
    init = static_init(imu, "eqvio imu")
    rig = CameraRig.mono(gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0), recording.T_imu_cam, recording.measurement_sigma)
    estimator = VioEstimator(combined_params(noise), rig, options)
    first_stamp, first_observations = recording.frames[0]
    estimator.initialize(first_stamp, init.T_world_imu(), np.zeros(3), init.bias(), first_observations)
    started = time.perf_counter()
    for stamp, observations in recording.frames[1:]:
        estimator.add_frame(stamp, observations, imu)
    stamps, poses = estimator.finish()
    per_keyframe = (time.perf_counter() - started) / max(len(stamps) - 1, 1)
    return Trajectory(stamps, poses), per_keyframe, estimator


def edge_consistency(edges, trajectory: Trajectory, reference: Trajectory) -> dict:
    """Per edge kind: median chi-square of the reference's relative motion under the edge's
    information, and the median translation sigma."""
    def reference_pose(stamp: float) -> np.ndarray:
        return reference.poses[int(np.argmin(np.abs(reference.stamps - stamp)))]

    out = {}
    for kind in sorted({e.kind for e in edges}):
        chi2, sigma = [], []
        for e in (e for e in edges if e.kind == kind):
            T_ref = np.linalg.inv(reference_pose(trajectory.stamps[e.i])) @ reference_pose(trajectory.stamps[e.j])
            error = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(e.T_i_j) @ T_ref))
            chi2.append(float(error @ e.information @ error))
            sigma.append(float(np.mean(np.sqrt(np.diag(np.linalg.inv(e.information))[3:]))))
        out[kind] = {"edges": len(chi2), "median_chi2_vs_gt": float(np.median(chi2)),
                     "median_sigma_mm": 1e3 * float(np.median(sigma))}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--keyframe-every", type=int, default=2)
    args = parser.parse_args()
    csv_path = Path(gtsam.__file__).parent / "Data" / "eqvio_processed_30s.csv"
    recording = read_eqvio_csv(csv_path)
    euroc = open_dataset(DATA / "euroc_v101_micro",
                         DatasetConfig(gt_path=str(DATA / "euroc_v101_micro" / "groundtruth_vicon2gt.csv")))
    reference = euroc.ground_truth
    noise = euroc.calibration.imu_noise
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    variants = {"full": VioOptions(keyframe_every=args.keyframe_every),
                "vision_only": VioOptions(keyframe_every=args.keyframe_every, use_imu=False),
                "imu_only": VioOptions(keyframe_every=args.keyframe_every, use_vision=False)}
    table = Table(title="EuRoC V1_01, 30 s of real tracks + IMU, ATE against vicon2gt (SE3)")
    for column in ("estimator", "ATE rmse m", "ATE max m", "keyframes", "ms / keyframe"):
        table.add_column(column)
    for name, options in variants.items():
        try:
            trajectory, per_keyframe, estimator = run(recording, noise, options)
            (args.out / f"{name}_tum.txt").write_text(format_tum(trajectory))
            if name == "full":  # its factors as imu / vio edges of a pose graph (T_world_imu nodes)
                edges = estimator.export_edges()
                graph_json_text, graph_g2o_text = trajectory_graph_texts(trajectory, edges)
                (args.out / "full_graph.json").write_text(graph_json_text)
                (args.out / "full_graph.g2o").write_text(graph_g2o_text)
                results["exported_edges"] = edge_consistency(edges, trajectory, reference)
            result = ate(trajectory, reference, "se3", max_diff=0.005)
            results[name] = {"ate_rmse_m": result.stats.rmse, "ate_max_m": result.stats.max,
                             "keyframes": len(trajectory), "ms_per_keyframe": 1e3 * per_keyframe}
            table.add_row(name, f"{result.stats.rmse:.3f}", f"{result.stats.max:.3f}", str(len(trajectory)),
                          f"{1e3 * per_keyframe:.1f}")
        except RuntimeError as exc:  # a vision-only graph can be indeterminate: report it
            results[name] = {"error": str(exc).splitlines()[0]}
            table.add_row(name, "failed", str(exc).splitlines()[0][:40], "-", "-")
    Console().print(table)
    for kind, r in results.get("exported_edges", {}).items():
        Console().print(f"exported {kind} edges: {r['edges']}, median translation sigma {r['median_sigma_mm']:.2f} mm, "
                        f"chi-square of the ground truth's relative motion: median {r['median_chi2_vs_gt']:.1f} "
                        f"(6 dof: 5.3 if consistent; vicon2gt's own noise is in it)")
    (args.out / "vio_eqvio.json").write_text(json.dumps(results, indent=2))
    Console().print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
