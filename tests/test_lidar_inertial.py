"""Lidar + IMU on the simulated sequence: the loader puts both on one clock, and the IMU factors
between lidar keyframes agree with the exact ground truth (gravity, chi-square). The factors are
not on by default: on real KISS-ICP odometry they raise the ATE (see the config description)."""

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from slam_app.datasets import open_dataset
from slam_app.graph.imu_factors import ImuChain
from slam_app.graph.pose_graph import PoseGraph
from slam_app.pipeline import lidar_imu_link
from slam_app.sim.sequence import SimConfig, cached_sequence
from slam_app.types import Keyframe


@pytest.fixture(scope="module")
def sim():
    config = SimConfig(duration_s=12.0)
    return config, open_dataset(cached_sequence(config))


def test_sim_loader_has_lidar_and_imu_on_one_clock(sim):
    config, dataset = sim
    assert dataset.name == "sim" and dataset.lidar_count() == 120
    link = lidar_imu_link(dataset)
    assert link is not None
    assert link.imu.stamps[0] == pytest.approx(0.0, abs=1e-9)  # the 1 s clock offset is removed
    assert np.allclose(link.T_lidar_imu, np.linalg.inv(config.T_body_lidar()))


def test_imu_factors_agree_with_the_exact_trajectory(sim):
    config, dataset = sim
    link = lidar_imu_link(dataset)
    reference = dataset.ground_truth  # T_lidar0_lidar, exact
    graph = PoseGraph(qr=True)
    chain = ImuChain(link, graph)
    keyframes = []
    for n, index in enumerate(range(0, 100)):
        keyframe = Keyframe(n, index, float(reference.stamps[index]), reference.poses[index], np.zeros((1, 3)))
        keyframes.append(keyframe)
        graph.add_node(n, keyframe.stamp, keyframe.T_world_lidar)
        chain.add(keyframes)
    # gravity in the lidar0 frame from odometry + specific force while the car drives a curve
    R_world_lidar0 = (config.road.T_world_body(np.array([0.0]))[0] @ config.T_body_lidar())[:3, :3]
    assert chain.gravity_world == pytest.approx(R_world_lidar0.T @ [0, 0, -9.81], abs=0.02)
    assert chain.factors == 99
    # poses held at the truth, velocities and biases solved: each 15-dof factor near its chi-square
    factors = graph.full_graph()
    held = gtsam.noiseModel.Isotropic.Sigma(6, 1e-7)
    for k in keyframes:
        factors.add(gtsam.PriorFactorPose3(X(k.id), gtsam.Pose3(k.T_world_lidar), held))
    params = gtsam.LevenbergMarquardtParams()
    params.setLinearSolverType("MULTIFRONTAL_QR")
    values = gtsam.LevenbergMarquardtOptimizer(factors, graph._values({k.id: k.T_world_lidar for k in keyframes}),
                                              params).optimize()
    errors = [factor.error(values) for kind, factor in graph.extra_factors if kind == "imu"]
    assert np.median(errors) < 15.0  # 0.5 chi-square(15) has mean 7.5
