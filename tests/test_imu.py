"""IMU preintegration and static initialisation on real EuRoC data."""

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam_app.datasets import open_dataset
from slam_app.datasets.euroc import read_csv_rows
from slam_app.errors import InputError
from slam_app.imu.preintegration import check_imu, combined_params, preintegrate, static_init
from slam_app.types import ImuBatch


def test_static_init_on_the_euroc_v101_start(shared_data):
    dataset = open_dataset(shared_data / "euroc_v101_micro")
    init = static_init(dataset.imu, "imu0")
    assert init.start < 200  # the MAV stands on the ground in its first seconds (rotors vibrate)
    gt = read_csv_rows(shared_data / "euroc_v101_micro" / "groundtruth_vicon2gt.csv", 17)
    gt_bias = gt[0, 11:14]
    assert np.abs(init.gyro_bias - gt_bias).max() < 2e-3
    # gravity direction in the IMU frame against the ground truth attitude
    R_world_imu = Rotation.from_quat(gt[0, [5, 6, 7, 4]]).as_matrix()
    up_gt = R_world_imu.T @ [0.0, 0.0, 1.0]
    angle = np.degrees(np.arccos(np.clip(up_gt @ init.gravity_in_imu(), -1, 1)))
    assert angle < 0.5


def test_one_second_preintegration_from_ground_truth_states(shared_data):
    """EuRoC V1_02 (aggressive motion): 1 s windows from the official GT state (pose,
    velocity, bias) land within 5 cm (median) of the GT position."""
    folder = shared_data / "euroc_v102_imu_gt"
    dataset = open_dataset(folder)
    imu = dataset.imu
    gt = read_csv_rows(folder / "mav0" / "state_groundtruth_estimate0" / "data.csv", 17)
    gt_t = gt[:, 0] * 1e-9
    params = combined_params(dataset.calibration.imu_noise)
    errors = []
    for t0 in np.arange(imu.stamps[0] + 1.0, imu.stamps[-1] - 1.5, 1.0):
        k0 = int(np.searchsorted(gt_t, t0))
        k1 = int(np.searchsorted(gt_t, gt_t[k0] + 1.0))
        if k1 >= len(gt_t) or abs(gt_t[k1] - gt_t[k0] - 1.0) > 0.01:
            continue
        R0 = Rotation.from_quat(gt[k0, [5, 6, 7, 4]]).as_matrix()
        state = gtsam.NavState(gtsam.Rot3(R0), gt[k0, 1:4], gt[k0, 8:11])
        bias = gtsam.imuBias.ConstantBias(gt[k0, 14:17], gt[k0, 11:14])
        pim = preintegrate(imu, gt_t[k0], gt_t[k1], bias, params)
        predicted = pim.predict(state, bias)
        errors.append(np.linalg.norm(predicted.position() - gt[k1, 1:4]))
    assert len(errors) > 30
    assert np.median(errors) < 0.05


def test_out_of_order_samples_are_an_error_and_gaps_are_reported():
    stamps = np.array([0.0, 0.005, 0.01, 0.3, 0.305])
    imu = ImuBatch(stamps, np.zeros((5, 3)), np.tile([0, 0, 9.81], (5, 1)))
    gaps = check_imu(imu, "imu0")
    assert gaps == [(0.01, pytest.approx(0.29))]
    bad = ImuBatch(stamps[[0, 2, 1, 3, 4]], np.zeros((5, 3)), np.zeros((5, 3)))
    with pytest.raises(InputError, match="out of order"):
        check_imu(bad, "imu0")


def test_rotations_over_many_intervals_at_once_follow_the_samples_zero_order_hold():
    """``integrate_rotations`` against the product of each held sample's exponential, interval
    by interval: inside the samples, before the first, past the last, across a repeated stamp,
    and an empty interval (identity)."""
    from slam_app.imu.preintegration import held_samples, integrate_rotation, integrate_rotations

    rng = np.random.default_rng(3)
    stamps = np.sort(rng.uniform(0.0, 10.0, 400))
    stamps[100] = stamps[99]
    imu = ImuBatch(stamps, rng.normal(0.0, 1.0, (400, 3)), rng.normal(0.0, 1.0, (400, 3)))
    bias = np.array([0.1, -0.2, 0.05])
    t0 = np.concatenate([[-2.0, -1.0, stamps[10], stamps[399], 12.0, 5.0], rng.uniform(-1.0, 11.0, 300)])
    t1 = np.concatenate([[-1.5, stamps[0], stamps[20], 13.0, 13.0, 5.0], t0[6:] + rng.uniform(0.0, 0.5, 300)])

    def reference(a: float, b: float) -> np.ndarray:
        R = np.eye(3)
        for i, dt in held_samples(imu, a, b):
            R = R @ gtsam.Rot3.Expmap((imu.gyro[i] - bias) * dt).matrix()
        return R

    together = integrate_rotations(imu, t0, t1, bias)
    for k in range(len(t0)):
        np.testing.assert_allclose(together[k], reference(t0[k], t1[k]), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(together[5], np.eye(3))
    np.testing.assert_allclose(integrate_rotation(imu, 1.0, 2.0, bias), reference(1.0, 2.0), rtol=0, atol=1e-12)


def _road_imu_factor_errors(lever_arm_correction: bool) -> np.ndarray:
    """Chi-square of CombinedImuFactors at the true states of the simulator's town road, noise-free
    IMU at the body, the graph's body at the lidar 0.5 m away from it (its ``lidar_offset_m``)."""
    from gtsam.symbol_shorthand import B, V, X

    from slam_app.graph.imu_factors import ImuChain, LidarImu
    from slam_app.graph.pose_graph import PoseGraph
    from slam_app.sim.sensors import ImuModel, simulate_imu
    from slam_app.sim.sequence import SimConfig
    from slam_app.types import ImuNoise

    config = SimConfig()
    road, model = config.road, ImuModel()
    samples = simulate_imu(road, np.eye(3), 60.0, model, np.random.default_rng(0), noise=False)
    imu = ImuBatch(samples["stamps"], samples["gyro"], samples["accel"])
    T_body_lidar = config.T_body_lidar()
    params = combined_params(ImuNoise(model.gyro_noise_density, model.gyro_random_walk, model.accel_noise_density,
                                      model.accel_random_walk), gravity_vector=np.array([0.0, 0.0, -9.81]))
    params.setBodyPSensor(gtsam.Pose3(np.linalg.inv(T_body_lidar)))
    stamps = np.arange(1.0, 55.0, 0.3)
    T_world_body = road.T_world_body(stamps)
    T_world_lidar = T_world_body @ T_body_lidar
    omega = np.zeros((len(stamps), 3))
    omega[:, 2] = road.yaw_rate(stamps)
    v_lidar = road.velocity(stamps) + np.cross(omega, T_world_body[:, :3, :3] @ T_body_lidar[:3, 3])
    zero = gtsam.imuBias.ConstantBias()
    # the lidar chain's own lever arm (the IMU sits at the body's origin: T_lidar_imu = T_body_lidar^-1)
    chain = ImuChain(LidarImu(ImuNoise(1e-3, 1e-4, 1e-2, 1e-3), np.linalg.inv(T_body_lidar)), PoseGraph())
    chi2 = []
    for k in range(len(stamps) - 1):
        pim = preintegrate(imu, stamps[k], stamps[k + 1], zero, params,
                           lever_arm=chain.lever_arm if lever_arm_correction else None)
        factor = gtsam.CombinedImuFactor(X(0), V(0), X(1), V(1), B(0), B(1), pim)
        values = gtsam.Values()
        for j, key in ((k, 0), (k + 1, 1)):
            values.insert(X(key), gtsam.Pose3(T_world_lidar[j]))
            values.insert(V(key), v_lidar[j])
            values.insert(B(key), zero)
        chi2.append(2 * factor.error(values))
    return np.asarray(chi2)


def test_preintegration_at_a_lever_arm_carries_the_tangential_acceleration():
    """gtsam's body_P_sensor moves the specific force to the body with the centripetal term
    only: where the road's turns begin and end (yaw acceleration) the factor at the true states
    is then several sigmas off. With the tangential term the noise-free IMU fits the truth."""
    without = _road_imu_factor_errors(False)
    with_term = _road_imu_factor_errors(True)
    assert without.max() > 15.0  # (22 at the onset of a turn, 0.22 with the term)
    assert with_term.max() < 0.5 and with_term.mean() < 0.05


def test_angular_acceleration_of_a_ramped_rate_and_its_ends():
    """A yaw rate ramping at 0.4 rad/s^2 then constant: the estimate is the ramp inside either
    stretch, at the first and the last sample too (one-sided there)."""
    from slam_app.imu.preintegration import angular_acceleration

    stamps = np.arange(0.0, 2.0, 0.005)
    rate = np.where(stamps < 1.0, 0.4 * stamps, 0.4)
    gyro = np.column_stack([np.zeros_like(stamps), np.zeros_like(stamps), rate])
    imu = ImuBatch(stamps, gyro, np.zeros_like(gyro))
    indices = np.arange(len(stamps))
    alpha = angular_acceleration(imu, indices)
    ramp, flat = stamps < 0.9, stamps > 1.1
    np.testing.assert_allclose(alpha[ramp, 2], 0.4, atol=1e-9)
    np.testing.assert_allclose(alpha[flat, 2], 0.0, atol=1e-9)
    np.testing.assert_allclose(alpha[:, :2], 0.0)
    # the same samples asked for in pieces give the same estimates
    pieces = [angular_acceleration(imu, indices[:7]), angular_acceleration(imu, indices[7:])]
    np.testing.assert_allclose(np.vstack(pieces), alpha)
