"""Monocular VO front-ends on one footing (the AFIT comparison): a grid of KLT-tracked corners
and ORB descriptors with a ratio test, on the real KITTI 07 images (kitti07_mono_160: 160
frames, 90 m, no IMU in this recording). AKAZE, AFIT's descriptor method, is not here: the
pinned opencv-python-headless 5.1 no longer has it (OpenCV 5 moved it to the contrib build).

    python bench/vo_frontends.py [--out bench/results] [--camera-height 1.65]

Per front-end: frame-to-frame rotation error against the GT (essential matrix on the common
tracks of each frame pair), the monocular VO's Sim3 ATE (up to scale), and its SE3 ATE with the
scale from the known camera height (``slam_app.vio.ground_scale``: the road plane below the
horizon; KITTI's camera is 1.65 m above it), with that scale's error against the true one
(the Sim3 alignment's); and the KLT row on the left images of kitti01_stereo_51 (the same car
and camera on a highway ramp), the second recording for that scale. Prints one table, writes
``vo_frontends_<stamp>.json``. The hybrid row (a front-end fused with an IMU) is in
bench/vio_backends.py: this recording has no IMU.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from bench_json import write_results
from rich.console import Console
from rich.table import Table
from scipy.spatial.transform import Rotation

from slam_app.datasets import open_dataset
from slam_app.evaluation import ate
from slam_app.vio.ground_scale import scale_from_heights, scaled
from slam_app.vio.mono_vo import mono_vo_ground
from slam_app.vio.tracking import FeatureTracker, TrackerOptions, camera_matrix, essential_ransac

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"


def tracked(mode: str, folder: str = "kitti07_mono_160"):
    """(dataset, K, cam0 tracks per frame, tracking ms per frame) of a KITTI image folder."""
    dataset = open_dataset(DATA / folder)
    K = camera_matrix(dataset.calibration.cameras["cam0"])
    tracker = FeatureTracker(K, TrackerOptions(mode=mode))
    images = [frame.image() for frame in dataset.stream() if frame.cam_id == "cam0"]
    started = time.perf_counter()
    observations = [tracker.step(image) for image in images]
    return dataset, K, observations, 1e3 * (time.perf_counter() - started) / len(observations)


def rotation_errors_deg(observations: list[dict], K: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """Per frame pair: the essential matrix's rotation (on the pair's common tracks) against the
    GT's, deg (NaN: no two-view geometry); and the common tracks' count."""
    errors, carried = [], []
    for k in range(1, len(observations)):
        common = [i for i in observations[k] if i in observations[k - 1]]
        carried.append(len(common))
        relative = essential_ransac(np.array([observations[k - 1][i] for i in common]).reshape(-1, 2),
                                    np.array([observations[k][i] for i in common]).reshape(-1, 2), K, 1.0, seed=k)
        if relative is None:  # no two-view geometry: counted, not an error figure
            errors.append(np.nan)
            continue
        R_gt = (np.linalg.inv(poses[k]) @ poses[k - 1])[:3, :3]
        errors.append(np.degrees(Rotation.from_matrix(relative.R_b_a.T @ R_gt).magnitude()))
    return np.asarray(errors), carried


def frontend_row(mode: str, camera_height_m: float, folder: str = "kitti07_mono_160") -> dict:
    dataset, K, observations, ms_per_frame = tracked(mode, folder)
    errors, carried = rotation_errors_deg(observations, K, dataset.ground_truth.poses)
    trajectory, heights = mono_vo_ground(observations, dataset.stamps, K)
    sim3 = ate(trajectory, dataset.ground_truth, "sim3", max_diff=0.01)
    # min_pairs=1: the bench reports a scale from however few pairs (the pipeline needs 10)
    ground = scale_from_heights(heights, camera_height_m, min_pairs=1, min_fraction=0.0)
    metric = ate(scaled(trajectory, ground.scale), dataset.ground_truth, "se3", max_diff=0.01)
    return {"recording": folder, "front_end": mode, "rotation_error_median_deg": float(np.nanmedian(errors)),
            "rotation_error_max_deg": float(np.nanmax(errors)), "pairs_without_geometry": int(np.isnan(errors).sum()),
            "tracks_carried_median": float(np.median(carried)),
            "sim3_ate_m": sim3.stats.rmse, "true_scale": float(sim3.scale), "height_scale": ground.scale,
            "height_scale_error": ground.scale / float(sim3.scale) - 1.0,
            "median_height_scale_error": ground.median_scale / float(sim3.scale) - 1.0,
            "frame_pairs_with_ground": ground.frames_with_ground, "frame_pairs": ground.frame_pairs,
            "heights_in_true_metres": [float(h) for h in heights * float(sim3.scale)],
            "height_se3_ate_m": metric.stats.rmse, "tracking_ms_per_frame": ms_per_frame}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    parser.add_argument("--camera-height", type=float, default=1.65, help="camera above the road, m (KITTI)")
    args = parser.parse_args()
    rows = [frontend_row(mode, args.camera_height) for mode in ("klt", "orb")]
    # the same car and camera height on another drive: the left images of kitti01_stereo_51
    rows.append(frontend_row("klt", args.camera_height, "kitti01_stereo_51"))
    table = Table(title="monocular VO front-ends on real KITTI images (official GT)")
    for column in ("recording", "front-end", "rotation error median / max deg", "tracks carried", "Sim3 ATE m",
                   "scale from height: error (peak / median)", "pairs with ground", "SE3 ATE m (height scale)",
                   "ms / frame"):
        table.add_column(column)
    for r in rows:
        table.add_row(r["recording"], r["front_end"],
                      f"{r['rotation_error_median_deg']:.4f} / {r['rotation_error_max_deg']:.3f}",
                      f"{r['tracks_carried_median']:.0f}", f"{r['sim3_ate_m']:.3f}",
                      f"{100 * r['height_scale_error']:+.1f} % / {100 * r['median_height_scale_error']:+.1f} %",
                      f"{r['frame_pairs_with_ground']} / {r['frame_pairs']}",
                      f"{r['height_se3_ate_m']:.3f}", f"{r['tracking_ms_per_frame']:.0f}")
    Console(width=170).print(table)
    path = write_results(args.out, "vo_frontends", {"camera_height_m": args.camera_height, "rows": rows})
    Console().print(f"wrote {path}")


if __name__ == "__main__":
    main()
