"""Lidar + IMU on the simulated sequence: the loader puts both on one clock, and the IMU factors
between lidar keyframes agree with the exact ground truth (gravity, chi-square), the gravity fit
survives a bad registration, and the factors lower the ATE of KISS-ICP odometry."""

import json

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from slam_app.datasets import open_dataset
from slam_app.graph.imu_factors import ImuChain, gravity_from_positions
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
    for n, index in enumerate(range(0, 120)):
        keyframe = Keyframe(n, index, float(reference.stamps[index]), reference.poses[index], np.zeros((1, 3)))
        keyframes.append(keyframe)
        graph.add_node(n, keyframe.stamp, keyframe.T_world_lidar)
        chain.add(keyframes)
    # gravity in the lidar0 frame from odometry + specific force while the car drives a curve
    R_world_lidar0 = (config.road.T_world_body(np.array([0.0]))[0] @ config.T_body_lidar())[:3, :3]
    assert chain.gravity_world == pytest.approx(R_world_lidar0.T @ [0, 0, -9.81], abs=0.02)
    assert chain.factors == 119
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


def test_gravity_fit_ignores_one_bad_registration(sim):
    """The keyframe-position fit is exact on the true poses and keeps a start-up transient (the
    first keyframe 0.7 m off, as KISS-ICP's first, undeskewed scan gives) from tilting gravity."""
    config, dataset = sim
    link = lidar_imu_link(dataset)
    reference = dataset.ground_truth
    index = np.arange(0, 101, 3)  # 10 s of keyframes, 0.3 s apart
    T_world_imu = reference.poses[index] @ link.T_lidar_imu
    R_world_lidar0 = (config.road.T_world_body(np.array([0.0]))[0] @ config.T_body_lidar())[:3, :3]
    truth = R_world_lidar0.T @ [0, 0, -9.81]

    def angle_deg(g):
        return np.degrees(np.arccos(np.clip(np.dot(g, truth) / 9.81**2, -1, 1)))

    assert angle_deg(gravity_from_positions(reference.stamps[index], T_world_imu, link.imu)) < 0.05
    corrupted = T_world_imu.copy()
    corrupted[0, :3, 3] += [0.7, 0.0, 0.0]
    assert angle_deg(gravity_from_positions(reference.stamps[index], corrupted, link.imu)) < 0.1


def _ate(sequence, imu_factors: bool, tmp_path) -> float:
    from slam_app.config import load_config
    from slam_app.pipeline import run_mapping
    from slam_app.session import RunDirectory

    config = load_config()
    config.loop.enabled = False  # only the IMU differs
    config.lidar.imu_factors = imu_factors
    run = RunDirectory.create(tmp_path / ("imu" if imu_factors else "lidar"))
    metrics = run_mapping(open_dataset(sequence, config.dataset), config, run)
    edges = [e for e in json.loads((run.path / "graph.json").read_text())["edges"] if e["kind"] == "imu"]
    assert len(edges) == (metrics["graph"]["imu_factors"] if imu_factors else 0)
    assert all(np.all(np.linalg.eigvalsh(np.array(e["information_rot_trans"])) > 0) for e in edges)
    return metrics["evaluation"]["ate"]["rmse"]


def test_imu_factors_lower_the_ate_of_lidar_odometry(tmp_path):
    """30 s of the simulated drive, loop closure off: KISS-ICP's edges alone against the same edges
    with IMU factors (bench/lidar_inertial_sim.py runs the full 95 s). Not true of every
    length: at 45 s the IMU factors raise the ATE (bench/lidar_inertial_sim.py --duration 45),
    which is why they stay off by default; this guards the 30 s case against regressions."""
    sequence = cached_sequence(SimConfig(duration_s=30.0))
    lidar_only = _ate(sequence, False, tmp_path)
    lidar_inertial = _ate(sequence, True, tmp_path)
    assert lidar_inertial < 0.9 * lidar_only
