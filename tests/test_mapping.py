"""`slam-app map` end to end on real lidar data."""

import json
import os
import platform

import numpy as np
import open3d as o3d
import pytest

from slam_app.lidar.keyframes import rotation_angle_deg
from slam_app.pipelines.allocator import environment_sets_malloc
from slam_app.session import INCOMPLETE, load_run
from slam_app.trajectory import read_trajectory, read_tum
from tests.helpers import edge_chi2


def test_kitti_ate_and_run_directory(kitti_run, kitti_scans):
    metrics = json.loads((kitti_run / "metrics.json").read_text())
    assert metrics["status"] == "complete" and not (kitti_run / INCOMPLETE).exists()
    assert metrics["frames"]["registered"] == 101 and metrics["frames"]["skipped"] == 0
    # ATE against the reference poses moved to the lidar frame: the sensor profile's LOAM (plain
    # kiss-icp ~0.12 m, GenZ-ICP 0.096 m)
    assert metrics["evaluation"]["ate"]["rmse"] <= 0.096
    # the odometry edges' information matches their errors against the reference (6 if exact;
    # 95 % trimmed mean): what calibrates it
    chi2 = np.sort(edge_chi2(json.loads((kitti_run / "graph.json").read_text()),
                             read_tum(kitti_run / "groundtruth_tum.txt"), "odometry"))
    assert 3.0 <= chi2[: int(round(0.95 * len(chi2)))].mean() <= 12.0
    assert metrics["evaluation"]["ate"]["pairs"] == 101
    for stage in ("load", "register", "keyframe", "map"):
        assert metrics["stages"][stage]["total_ms"] > 0
    assert metrics["peak_rss_mb"] > 50 and metrics["scans_per_s"] > 0
    # the RAM the live estimate holds per keyframe, measured by the run (0.60 MB on 2026-12-24,
    # a third of it the keyframe's points): a regression towards the 3.5 MB of issue 24 fails
    memory = metrics["memory"]
    assert 0 < memory["rss_per_keyframe_mb"] < 1.0, memory
    # the peak after each phase, the final batch's steps among them (101 scans of a drive that
    # does not come back: no loops, so no GNC; no IMU, so no QR pass), and each step's own log
    steps = [step["step"] for step in metrics["graph"]["batch_steps"]]
    assert steps == ["lm_cholesky"], metrics["graph"]["batch_steps"]
    assert list(memory["peak_rss_mb_after"]) == ["stream", "batch_lm_cholesky", "batch", "optimise", "map"]
    step = metrics["graph"]["batch_steps"][0]
    assert 1 <= step["iterations"] <= 100 and step["error"] >= 0
    assert list(metrics["final_batch_steps_s"]) == ["batch_lm_cholesky"]
    assert 0 < metrics["final_batch_steps_s"]["batch_lm_cholesky"] <= metrics["stages"]["optimize"]["total_ms"] / 1e3
    # glibc's malloc thresholds fixed for the run (pipelines/allocator.py), and said so
    if platform.libc_ver()[0] != "glibc":
        assert metrics["allocator"]["reason"].startswith("not glibc")
    elif environment_sets_malloc(os.environ) is not None:
        assert metrics["allocator"]["reason"].startswith("the environment sets malloc")
    else:
        assert metrics["allocator"] == {"fixed": True, "mmap_threshold_bytes": 64 * 2**20,
                                        "trim_threshold_bytes": 2**30}
    # the keyframe scans: the newest two and a bounded cache in RAM, the rest read back from keyframes/
    from slam_app.core.slam import KEYFRAME_SCANS_CACHED

    scans = metrics["keyframe_scans"]
    assert scans["in_ram"] <= 2 + KEYFRAME_SCANS_CACHED
    assert scans["read_back"] >= metrics["frames"]["keyframes"] - 2, scans  # the map read them all
    assert max(memory["peak_rss_mb_after"].values()) == pytest.approx(metrics["peak_rss_mb"], abs=1.0)
    tum = read_trajectory(kitti_run / "trajectory_tum.txt")
    kitti = read_trajectory(kitti_run / "trajectory_kitti.txt", stamps=tum.stamps)
    assert len(tum) == 101
    np.testing.assert_allclose(tum.poses, kitti.poses, atol=1e-12)
    np.testing.assert_allclose(tum.stamps, np.arange(101) * 0.1, atol=1e-12)
    assert (kitti_run / "config.yaml").is_file() and (kitti_run / "log.txt").stat().st_size > 0


def test_keyframes_follow_thresholds_and_rebuild_the_map(kitti_run):
    run = load_run(kitti_run)
    keyframes = run.keyframes
    assert 30 < len(keyframes) < 101
    poses = [np.array(k["T_world_lidar"]) for k in keyframes]
    for a, b in zip(poses, poses[1:]):
        rel = np.linalg.inv(a) @ b
        assert np.linalg.norm(rel[:3, 3]) >= 1.0 or rotation_angle_deg(rel[:3, :3]) >= 10.0
    # keyframe scans are in the lidar frame: centred on the sensor, not on the world path
    far = run.keyframe_points(keyframes[-1])
    assert np.linalg.norm(np.median(far, axis=0)) < 20
    cloud = o3d.t.io.read_point_cloud(str(kitti_run / "map.ply"))
    points = cloud.point["positions"].numpy()
    assert points.dtype == np.float64 and len(points) == run.metrics["map_points"]
    # the map spans the 83 m drive along +x
    assert points[:, 0].max() - points[:, 0].min() > 100


def test_livox_maps_without_error(livox_run):
    metrics = json.loads((livox_run / "metrics.json").read_text())
    assert metrics["status"] == "complete"
    assert metrics["frames"]["registered"] == 314 and metrics["frames"]["skipped"] == 0
    assert np.isfinite(metrics["evaluation"]["ate"]["rmse"])


def test_start_and_max_frames(kitti_scans, tmp_path):
    from tests.helpers import run_cli

    result = run_cli("map", kitti_scans, "--out", tmp_path / "slice", "--start", 20, "--max-frames", 10)
    assert result.returncode == 0, result.stderr
    run = load_run(tmp_path / "slice")
    np.testing.assert_allclose(run.trajectory.stamps, 2.0 + 0.1 * np.arange(10), atol=1e-9)
    np.testing.assert_allclose(run.trajectory.poses[0], np.eye(4), atol=1e-9)
