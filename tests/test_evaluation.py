"""ATE / RPE against evo (test-only oracle) on real trajectories, and exact cases."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam_app.datasets import open_dataset
from slam_app.evaluation import associate, ate, rpe
from slam_app.trajectory import Trajectory, read_trajectory


def _evo(trajectory: Trajectory):
    from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(poses_se3=list(trajectory.poses), timestamps=trajectory.stamps.copy())


def test_ate_and_rpe_agree_with_evo_on_a_real_run(kitti_run, kitti_scans):
    from evo.core import metrics, sync

    estimate = read_trajectory(kitti_run / "trajectory_tum.txt")
    reference = open_dataset(kitti_scans).ground_truth
    ours = ate(estimate, reference, "se3", max_diff=0.01)
    ref_evo, est_evo = sync.associate_trajectories(_evo(reference), _evo(estimate), max_diff=0.01)
    est_evo.align(ref_evo, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref_evo, est_evo))
    assert ours.stats.rmse == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), abs=1e-6)
    assert ours.stats.max == pytest.approx(ape.get_statistic(metrics.StatisticsType.max), abs=1e-6)

    ours_rpe = rpe(estimate, reference, delta=1, max_diff=0.01)
    ref_evo, est_evo = sync.associate_trajectories(_evo(reference), _evo(estimate), max_diff=0.01)
    rpe_evo = metrics.RPE(metrics.PoseRelation.translation_part, delta=1, delta_unit=metrics.Unit.frames)
    rpe_evo.process_data((ref_evo, est_evo))
    assert ours_rpe["translation_m"]["rmse"] == pytest.approx(
        rpe_evo.get_statistic(metrics.StatisticsType.rmse), abs=1e-6)
    # the reference's 6-digit rotations are not orthonormal enough for evo's SO(3) check:
    # project both inputs onto SO(3) for the rotation comparison
    u, _, vt = np.linalg.svd(reference.poses[:, :3, :3])
    projected = Trajectory(reference.stamps, reference.poses.copy())
    projected.poses[:, :3, :3] = u @ vt
    ours_rpe = rpe(estimate, projected, delta=1, max_diff=0.01)
    ref_evo, est_evo = sync.associate_trajectories(_evo(projected), _evo(estimate), max_diff=0.01)
    rot_evo = metrics.RPE(metrics.PoseRelation.rotation_angle_deg, delta=1, delta_unit=metrics.Unit.frames)
    rot_evo.process_data((ref_evo, est_evo))
    assert ours_rpe["rotation_deg"]["rmse"] == pytest.approx(rot_evo.get_statistic(metrics.StatisticsType.rmse),
                                                              abs=1e-6)


def test_association_agrees_with_evo_on_euroc(shared_data):
    """Real 200 Hz GT against a real 10 Hz VO estimate (evo's test file), 10 ms window."""
    from evo.core import sync

    reference = open_dataset(shared_data / "euroc_v102_imu_gt").ground_truth
    estimate = read_trajectory(shared_data / "euroc_v102_imu_gt" / "gt" / "V102_estimate_from_evo_tests.txt")
    i, j = associate(estimate.stamps, reference.stamps, 0.01)
    ref_evo, est_evo = sync.associate_trajectories(_evo(reference), _evo(estimate), max_diff=0.01)
    np.testing.assert_array_equal(estimate.stamps[i], est_evo.timestamps)
    np.testing.assert_array_equal(reference.stamps[j], ref_evo.timestamps)
    # evo's own test data: ATE RMSE 0.092 m after SE(3) alignment (data README)
    assert ate(estimate, reference, "se3", 0.01).stats.rmse == pytest.approx(0.092, abs=0.002)


def test_ate_is_zero_after_a_known_rigid_and_similarity_transform(kitti_scans):
    reference = open_dataset(kitti_scans).ground_truth
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [40, -5, 3], degrees=True).as_matrix()
    T[:3, 3] = [10.0, -4.0, 2.0]
    moved = reference.transformed(T_left=T)
    result = ate(moved, reference, "se3")
    assert result.stats.max < 1e-9
    np.testing.assert_allclose(result.T_gt_est, np.linalg.inv(T), atol=1e-9)
    scaled = Trajectory(reference.stamps, reference.poses.copy())
    scaled.poses[:, :3, 3] *= 0.37
    assert ate(scaled, reference, "sim3").stats.max < 1e-9
    assert ate(scaled, reference, "se3").stats.rmse > 1.0
    assert ate(moved, reference, "none").stats.rmse > 5.0


def _straight(n: int, step: float = 1.0) -> Trajectory:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * step
    return Trajectory(np.arange(n) * 0.1, poses)


def test_kitti_metric_known_scale_drift():
    from slam_app.evaluation import kitti_metric

    reference = _straight(1000)
    estimate = Trajectory(reference.stamps, reference.poses.copy())
    estimate.poses[:, :3, 3] *= 1.01  # 1 cm too far per metre
    result = kitti_metric(estimate, reference)
    # the devkit ends a segment at the first frame strictly beyond the length (L + 1 m here)
    # and divides by the nominal L: each segment's error is 1 % x (L + 1) / L
    dist = np.arange(1000.0)
    segments = [(L + 1) / L for L in range(100, 801, 100) for start in dist[::10] if start + L < 999]
    assert result["segments"] == len(segments)
    assert result["translation_pct"] == pytest.approx(np.mean(segments), rel=1e-9)
    assert result["rotation_deg_per_100m"] == pytest.approx(0.0, abs=1e-9)


def test_kitti_metric_known_rotation_drift():
    from slam_app.evaluation import kitti_metric

    reference = _straight(900)
    yaw_per_metre = 1e-3
    poses = [np.eye(4)]
    for _ in range(899):
        step = np.eye(4)
        step[0, 3] = 1.0
        step[:3, :3] = Rotation.from_euler("z", yaw_per_metre).as_matrix()
        poses.append(poses[-1] @ step)
    estimate = Trajectory(reference.stamps, np.stack(poses))
    result = kitti_metric(estimate, reference)
    dist = np.arange(900.0)
    segments = [(L + 1) / L for L in range(100, 801, 100) for start in dist[::10] if start + L < 899]
    assert result["rotation_deg_per_100m"] == pytest.approx(100 * np.degrees(yaw_per_metre) * np.mean(segments),
                                                           rel=1e-9)


def _devkit_reference(poses_gt, poses_result):
    """Independent transcription of the devkit's evaluate_odometry.cpp (loops, no numpy tricks)."""
    import math

    dist = [0.0]
    for i in range(1, len(poses_gt)):
        dx = poses_gt[i][:3, 3] - poses_gt[i - 1][:3, 3]
        dist.append(dist[-1] + math.sqrt(float(dx @ dx)))
    errs = []
    for first_frame in range(0, len(poses_gt), 10):
        for length in [100, 200, 300, 400, 500, 600, 700, 800]:
            last_frame = -1
            for i in range(first_frame, len(dist)):
                if dist[i] > dist[first_frame] + length:
                    last_frame = i
                    break
            if last_frame == -1:
                continue
            pose_delta_gt = np.linalg.inv(poses_gt[first_frame]) @ poses_gt[last_frame]
            pose_delta_result = np.linalg.inv(poses_result[first_frame]) @ poses_result[last_frame]
            pose_error = np.linalg.inv(pose_delta_result) @ pose_delta_gt
            a, b, c = pose_error[0, 0], pose_error[1, 1], pose_error[2, 2]
            d = 0.5 * (a + b + c - 1.0)
            r_err = math.acos(max(min(d, 1.0), -1.0))
            t_err = math.sqrt(float(pose_error[:3, 3] @ pose_error[:3, 3]))
            errs.append((r_err / length, t_err / length))
    return 100 * sum(e[1] for e in errs) / len(errs), 100 * sum(e[0] for e in errs) / len(errs) * 180 / math.pi


def test_kitti_metric_on_real_kitti00_matches_devkit_transcription(shared_data):
    """Real KITTI 00 ground truth (first 1200 frames) against a drifting estimate made from
    it by perturbing every relative pose (seeded)."""
    from slam_app.evaluation import kitti_metric
    from slam_app.trajectory import read_kitti_poses

    gt = read_kitti_poses(shared_data / "kitti00_imu_gps_gt" / "KITTI_00_gt.txt")[:1200]
    rng = np.random.default_rng(42)
    estimate = [gt[0]]
    for k in range(1, len(gt)):
        rel = np.linalg.inv(gt[k - 1]) @ gt[k]
        noise = np.eye(4)
        noise[:3, :3] = Rotation.from_rotvec(rng.normal(scale=2e-4, size=3)).as_matrix()
        noise[:3, 3] = rng.normal(scale=0.01, size=3)
        estimate.append(estimate[-1] @ rel @ noise)
    estimate = np.stack(estimate)
    stamps = np.arange(len(gt)) * 0.1
    ours = kitti_metric(Trajectory(stamps, estimate), Trajectory(stamps, gt))
    t_pct, r_deg = _devkit_reference(gt, estimate)
    assert ours["translation_pct"] == pytest.approx(t_pct, rel=1e-12)
    assert ours["rotation_deg_per_100m"] == pytest.approx(r_deg, rel=1e-12)
    assert ours["segments"] > 400


def test_rpe_by_metres_and_seconds_on_known_drift():
    reference = _straight(200, step=0.5)  # 0.5 m per frame, 10 Hz
    estimate = Trajectory(reference.stamps, reference.poses.copy())
    estimate.poses[:, :3, 3] *= 1.02
    by_m = rpe(estimate, reference, delta=10.0, unit="m", max_diff=0.01)
    assert by_m["translation_m"]["mean"] == pytest.approx(0.2, abs=1e-9)  # 2 % of 10 m
    by_s = rpe(estimate, reference, delta=1.0, unit="s", max_diff=0.01)
    assert by_s["translation_m"]["mean"] == pytest.approx(0.1, abs=1e-9)  # 1 s = 5 m -> 10 cm


def test_eval_cli_writes_json_and_plots(kitti_run):
    import json

    from tests.helpers import run_cli

    result = run_cli("eval", kitti_run, "--delta", 10, "--delta-unit", "m")
    assert result.returncode == 0, result.stderr
    data = json.loads((kitti_run / "eval.json").read_text())
    assert data["ate"]["rmse"] <= 0.15 and data["rpe"]["unit"] == "m"
    assert data["kitti"]["segments"] == 0  # 83 m < 100 m
    for name in ("eval_top_view.png", "eval_error_over_distance.png"):
        assert (kitti_run / name).read_bytes()[:4] == b"\x89PNG"
