"""GPS-INS (IMU + GPS, no lidar): the first attitude from the fixes, the fused states against the
simulator's exact truth, the outlier gate, the bias-walk calibration, the GPS table reader, and
the real KITTI 00 drive beside gtsam's own IMUKittiExampleGPS (``bench/kitti00_fusion.py``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam_app.datasets.gps_table import read_gps_table
from slam_app.errors import InputError
from slam_app.graph.gps_ins import GpsInsSettings, calibrate_bias_walk, gps_ins
from slam_app.imu.gps_alignment import align_to_gps
from slam_app.sim.sensors import ImuModel, simulate_imu
from slam_app.sim.world import RoadLoop
from slam_app.trajectory import Trajectory
from slam_app.types import GpsFixes, ImuBatch, ImuNoise

REPO = Path(__file__).resolve().parents[1]
ROAD = RoadLoop(period_s=30.0)  # about 11 m/s with 1-3.7 m/s^2 that keeps turning: the attitude is observable
R_BODY_IMU = Rotation.from_euler("zyx", [30.0, 2.0, -3.0], degrees=True).as_matrix()
MODEL = ImuModel()
NOISE = ImuNoise(MODEL.gyro_noise_density, MODEL.gyro_random_walk, MODEL.accel_noise_density,
                 MODEL.accel_random_walk, MODEL.rate_hz)
STAMPS = np.arange(0.5, 99.0, 1.0)  # 1 Hz fixes


def _imu(noisy: bool) -> ImuBatch:
    samples = simulate_imu(ROAD, R_BODY_IMU, 100.0, MODEL, np.random.default_rng(0), noise=noisy)
    return ImuBatch(samples["stamps"], samples["gyro"], samples["accel"])


def _truth() -> tuple[np.ndarray, np.ndarray]:
    """IMU positions and R_world_imu at the fix stamps."""
    T = ROAD.T_world_body(STAMPS)
    return T[:, :3, 3], T[:, :3, :3] @ R_BODY_IMU


def _angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    return np.degrees(Rotation.from_matrix(np.swapaxes(R_a, -1, -2) @ R_b).magnitude())


def test_alignment_recovers_attitude_and_velocity_from_exact_fixes():
    positions, R_world_imu = _truth()
    alignment = align_to_gps(GpsFixes(STAMPS[:6], positions[:6]), _imu(noisy=False))
    assert _angle_deg(alignment.R_world_imu, R_world_imu[0]) < 0.1
    assert np.linalg.norm(alignment.velocity - ROAD.velocity(STAMPS[:1])[0]) < 0.01
    assert np.linalg.norm(alignment.position - positions[0]) < 0.01
    assert alignment.rms_m < 0.01


def test_alignment_covariance_matches_the_scatter_of_noisy_fits():
    positions, R_world_imu = _truth()
    imu = _imu(noisy=False)
    rng = np.random.default_rng(5)
    errors, predicted = [], []
    for _ in range(60):
        noisy = positions[:8] + rng.normal(scale=0.3, size=(8, 3))
        alignment = align_to_gps(GpsFixes(STAMPS[:8], noisy), imu, position_sigma_m=0.3, huber_m=1e6)
        errors.append(Rotation.from_matrix(alignment.R_world_imu @ R_world_imu[0].T).as_rotvec())  # world frame
        predicted.append(alignment.attitude_covariance)
    scatter = np.cov(np.array(errors).T)
    model = np.mean(predicted, axis=0)
    # each axis' spread within a factor 1.5 of the fit's own covariance (60 draws: about +-20 %)
    ratio = np.sqrt(np.diag(scatter) / np.diag(model))
    assert np.all((ratio > 1 / 1.5) & (ratio < 1.5)), ratio


def test_straight_driving_at_constant_speed_is_refused():
    stamps = np.arange(0.0, 40.0, 0.01)
    imu = ImuBatch(stamps, np.zeros((stamps.size, 3)), np.tile([0.0, 0.0, 9.81], (stamps.size, 1)))
    fix_stamps = np.arange(0.0, 39.0, 1.0)
    fixes = GpsFixes(fix_stamps, np.column_stack([10.0 * fix_stamps, np.zeros((fix_stamps.size, 2))]))
    with pytest.raises(ValueError, match="not observable"):
        gps_ins(imu, fixes, NOISE)


def test_gps_ins_follows_the_truth_with_a_lever_arm_and_gates_one_outlier():
    positions, R_world_imu = _truth()
    lever = np.array([0.5, 0.3, 1.0])  # the antenna in the IMU frame
    antenna = positions + np.einsum("nij,j->ni", R_world_imu, lever)
    measured = antenna + np.random.default_rng(1).normal(scale=0.3, size=antenna.shape)
    measured[40] += [15.0, 0.0, 0.0]
    result = gps_ins(_imu(noisy=True), GpsFixes(STAMPS, measured), NOISE,
                     GpsInsSettings(gps_sigma_m=0.3, lever_arm=tuple(lever)))
    states = slice(result.first_fix, None)
    position_error = np.linalg.norm(result.T_world_imu[:, :3, 3] - positions[states], axis=1)
    assert result.first_fix == 0 and len(result.stamps) == len(STAMPS)
    assert np.sqrt(np.mean(position_error**2)) < 0.25  # from fixes of 0.3 m per axis
    assert _angle_deg(result.T_world_imu[:, :3, :3], R_world_imu[states]).max() < 0.5
    assert result.gated == [40] and result.retaken == []
    assert 1.5 < result.mean_clipped_nis(21.1) < 4.5  # consistent: about 3 for the fix's 3 dimensions


def test_bias_walk_calibration_keeps_a_consistent_data_sheet():
    positions, _ = _truth()
    measured = positions + np.random.default_rng(2).normal(scale=0.3, size=positions.shape)
    calibration, result = calibrate_bias_walk(_imu(noisy=True), GpsFixes(STAMPS, measured), NOISE)
    assert calibration.factor == 1.0 and list(calibration.mean_nis) == [1.0]
    assert calibration.mean_nis[1.0] < 3.6 and result.gated == [] and len(result.stamps) > 90


def test_interpolated_trajectory_is_exact_between_two_poses():
    T0, T1 = np.eye(4), np.eye(4)
    T1[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    T1[:3, 3] = [2.0, -4.0, 6.0]
    middle = Trajectory(np.array([10.0, 12.0]), np.stack([T0, T1])).interpolated(np.array([11.0]))
    np.testing.assert_allclose(middle.poses[0, :3, 3], [1.0, -2.0, 3.0])
    np.testing.assert_allclose(middle.poses[0, :3, :3], Rotation.from_euler("z", 45, degrees=True).as_matrix(),
                               atol=1e-12)
    with pytest.raises(ValueError, match="outside"):
        Trajectory(np.array([10.0, 12.0]), np.stack([T0, T1])).interpolated(np.array([12.5]))


def test_gps_table_reads_fixes_onto_another_clock(tmp_path):
    path = tmp_path / "gps.txt"
    path.write_text("Time,X,Y,Z\n100.5,1,2,3\n101.5,4,5,6\n")
    fixes = read_gps_table(path, time_offset_s=100.0)
    np.testing.assert_allclose(fixes.stamps, [0.5, 1.5])
    np.testing.assert_allclose(fixes.positions, [[1, 2, 3], [4, 5, 6]])


@pytest.mark.parametrize(("text", "message"), [
    ("Time,X,Y,Z\n1,2,3,x\n", "not a numeric table"),
    ("Time,X,Y\n1,2,3\n", "expected rows 'Time,X,Y,Z'"),
    ("Time,X,Y,Z\n1,2,3,nan\n", "non-finite value in row 2"),
    ("Time,X,Y,Z\n1,2,3,4\n1,2,3,4\n", "do not increase at line 3"),
])
def test_gps_table_bad_input_is_one_line_naming_the_file(tmp_path, text, message):
    path = tmp_path / "gps.txt"
    path.write_text(text)
    with pytest.raises(InputError, match=message) as caught:
        read_gps_table(path)
    assert str(path) in str(caught.value) and "\n" not in str(caught.value)
    with pytest.raises(InputError, match="GPS file not found"):
        read_gps_table(tmp_path / "missing.txt")


def test_gps_ins_over_kitti00_is_no_worse_than_gtsams_example(shared_data, tmp_path):
    result = subprocess.run([sys.executable, str(REPO / "bench" / "kitti00_fusion.py"), "--part", "gps_ins", "--out",
                             str(tmp_path)],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    rows = json.loads(next(tmp_path.glob("kitti00_fusion_*.json")).read_text())["gps_ins"]
    gtsam_example = rows["gtsam IMUKittiExampleGPS, every 10th fix"]
    ours_sparse, ours = rows["ours, every 10th fix"], rows["ours, every fix"]
    assert ours_sparse["states"] == gtsam_example["states"] == 469
    assert ours_sparse["ate_rmse_m"] <= 1.1 * gtsam_example["ate_rmse_m"]
    assert ours["ate_rmse_m"] <= 1.1 * rows["GPS fixes alone"]["ate_rmse_m"]
    # the data sheet's bias walks are inconsistent with the fixes on this drive: the calibration
    # raises them, and with the data sheet's the gate rejects good fixes and the run drifts
    assert ours["bias_walk_factor"] > 1 and ours["mean_nis"] <= 3.3 and ours["gated"] <= 4
    assert rows["ours, every fix, data-sheet bias walk"]["ate_rmse_m"] > 2 * ours["ate_rmse_m"]
