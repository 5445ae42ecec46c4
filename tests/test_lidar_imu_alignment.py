"""The lidar-IMU clock offset and rotation measured against lidar odometry: the simulator's exact
motion with a known injected offset and rotation, and the real KITTI 00 frames 14-100."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam_app.datasets import open_dataset
from slam_app.graph.gps_ins import calibrate_bias_walk
from slam_app.imu.lidar_imu_alignment import align_lidar_imu
from slam_app.sim.sensors import ImuModel, simulate_imu
from slam_app.sim.world import RoadLoop
from slam_app.trajectory import Trajectory, read_tum
from slam_app.types import ImuBatch
from tests.helpers import example_manifest, run_cli


@pytest.mark.sim
def test_an_injected_offset_and_rotation_are_recovered_on_the_simulator():
    road = RoadLoop(period_s=30.0)  # yaw rate changing fast enough to time it (the 80 s loop barely does)
    R_body_imu = Rotation.from_euler("zyx", [90.0, 0.0, 180.0], degrees=True).as_matrix()  # IMU mounted turned
    samples = simulate_imu(road, R_body_imu, 60.0, ImuModel(), np.random.default_rng(3))
    offset = 0.030  # the IMU's clock runs 30 ms behind: its stamps are late
    imu = ImuBatch(samples["stamps"] + offset, samples["gyro"], samples["accel"])
    stamps = np.arange(1.0, 55.0, 0.1)
    T_world_lidar = road.T_world_body(stamps)  # the lidar at the body frame
    noise = Rotation.from_rotvec(np.random.default_rng(4).normal(scale=2e-4, size=(stamps.size, 3))).as_matrix()
    T_world_lidar[:, :3, :3] = T_world_lidar[:, :3, :3] @ noise  # lidar odometry's rotation error, 0.2 mrad
    R_imu_lidar = R_body_imu.T
    # the calibration we are given is 2 deg off about a horizontal axis of the IMU
    given = Rotation.from_rotvec(np.radians(2.0) * np.array([0.6, 0.8, 0.0])).as_matrix() @ R_imu_lidar
    found = align_lidar_imu(Trajectory(stamps, T_world_lidar), imu, given, search_s=0.05)
    assert abs(found.offset_s - offset) < 0.003, found.offset_s
    error_deg = np.degrees(Rotation.from_matrix(found.R_imu_lidar @ R_imu_lidar.T).magnitude())
    assert error_deg < 0.3, error_deg
    # a flat road turns about the vertical only: the rotation about it is not observable, and kept
    vertical_in_imu = R_imu_lidar @ np.array([0.0, 0.0, 1.0])
    assert len(found.unobserved_axes) == 1 and abs(found.unobserved_axes[0] @ vertical_in_imu) > 0.99


def test_kitti00_lidar_imu_offset_against_the_lidar_odometry(shared_data, tmp_path):
    """Frames 14-100 (the IMU's gap-free part): the measured offset is within 10 ms of the 21 ms
    found against visual rotations (bench/vio_kitti_stereo.py, on top of the README's 0.51 s)."""
    out = tmp_path / "run"
    manifest = example_manifest("kitti00_lidar_imu_gps.yaml", shared_data, tmp_path)
    config = tmp_path / "window.yaml"  # the IMU's 8.6 s gap-free span is shorter than the default window
    config.write_text("graph:\n  with_imu:\n    gravity_window_s: 5.0\n")
    result = run_cli("map", manifest, "--out", out, "--start", "14", "--config", config)
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    # the IMU factors' noise measured, not the data sheet's: the bias walks by GPS-INS over the
    # drive, the gyro's white noise and clock offset against the window's lidar rotations
    assert metrics["imu_noise"]["bias_walk_factor"] == 30.0, metrics["imu_noise"]
    gyro = metrics["graph"]["imu"]["gyro_calibration"]
    assert gyro["gyro_noise_density_used"] > 5 * gyro["gyro_noise_density_sheet"], gyro
    assert abs(gyro["clock_offset_s"]) < 0.05, gyro
    # GPS factors in the final batch: all 8 fixes, none gated, the antenna within 0.3 m of them
    assert metrics["graph"]["gps"]["factors"] == 8 and metrics["graph"]["gps"]["gated"] == 0, metrics["graph"]
    assert metrics["graph"]["gps"]["residual_rms_m"] < 0.3
    # graph.json holds them: from its nodes, T_gps_world and each fix, the residual the run reports
    graph = json.loads((out / "graph.json").read_text())
    nodes = {node["id"]: np.asarray(node["T_world_node"]) for node in graph["nodes"]}
    T_gps_world = np.asarray(graph["gps"]["T_gps_world"])
    residual = [np.linalg.norm((T_gps_world @ nodes[f["node"]] @ [*f["antenna_in_node_m"], 1.0])[:3]
                               - f["position_gps_m"]) for f in graph["gps"]["factors"]]
    assert len(residual) == 8
    assert np.sqrt(np.mean(np.square(residual))) == pytest.approx(metrics["graph"]["gps"]["residual_rms_m"], abs=1e-6)
    # against the lidar alone (no IMU or GPS factors), official GT: the ATE no worse than 5 %
    # and the rotation error between frames lower (0.1880 against 0.1801 m and 0.0721 against
    # 0.0749 deg with the IMU alone: python bench/kitti00_fusion.py --part lidar)
    alone = tmp_path / "alone.yaml"
    alone.write_text("graph:\n  imu_factors: false\n  gps_factors: false\n")
    result = run_cli("map", manifest, "--out", tmp_path / "alone", "--start", "14", "--config", alone)
    assert result.returncode == 0, result.stderr[-3000:]
    lidar = json.loads((tmp_path / "alone" / "metrics.json").read_text())["evaluation"]
    fused = metrics["evaluation"]
    assert metrics["graph"]["imu_factors"] >= 20
    assert fused["ate"]["rmse"] <= 1.05 * lidar["ate"]["rmse"], (fused["ate"], lidar["ate"])
    assert fused["rpe"]["rotation_deg"]["rmse"] < lidar["rpe"]["rotation_deg"]["rmse"]
    alignment = metrics["lidar_imu_alignment"]
    assert abs(alignment["clock_offset_s"] - 0.021) < 0.010, alignment
    assert alignment["poses"] >= 80
    # georeferenced: the lidar trajectory carried into the GPS frame by its 8 fixes agrees with
    # the GPS-INS estimate of the whole drive (IMU + GPS, no lidar) moved to the lidar
    placed = metrics["georeference"]
    assert placed["fixes_used"] == 8 and placed["residual_rms_m"] < 0.3, placed
    dataset = open_dataset(manifest)
    _, fused = calibrate_bias_walk(dataset.imu, dataset.gps, dataset.calibration.imu_noise)
    enu = read_tum(out / "trajectory_enu_tum.txt")
    inside = (fused.stamps > enu.stamps[0]) & (fused.stamps < enu.stamps[-1])
    lidar_from_ins = fused.T_world_imu[inside] @ dataset.calibration.T_base_lidar
    difference = np.linalg.norm(enu.interpolated(fused.stamps[inside]).positions - lidar_from_ins[:, :3, 3], axis=1)
    assert inside.sum() >= 8 and np.sqrt(np.mean(difference**2)) < 0.5, difference
