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
