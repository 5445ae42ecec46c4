"""Lidar + IMU on the simulated sequence: the loader puts both on one clock, and the IMU factors
between lidar keyframes agree with the exact ground truth (gravity, chi-square), the gravity fit
survives a bad registration, and the factors lower the ATE of KISS-ICP odometry."""

import json

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from slam_app.datasets import open_dataset
from slam_app.graph.imu_factors import ImuChain
from slam_app.graph.pose_graph import PoseGraph
from slam_app.imu.gravity import gravity_from_positions
from slam_app.pipelines.lidar import lidar_imu_link
from slam_app.sim.sequence import SimConfig, cached_sequence
from slam_app.types import Keyframe

pytestmark = pytest.mark.sim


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
    values = gtsam.LevenbergMarquardtOptimizer(factors, graph.values_at({k.id: k.T_world_lidar for k in keyframes}),
                                              params).optimize()
    errors = [factor.error(values) for kind, factor in graph.extra_factors if kind == "imu"]
    assert np.median(errors) < 15.0  # 0.5 chi-square(15) has mean 7.5


def test_gravity_fit_ignores_one_bad_registration(sim):
    """The keyframe-position fit is exact on the true poses and keeps a start-up transient (the
    first keyframe 0.7 m off, as KISS-ICP's first, undeskewed scan gives) from tilting gravity
    or from moving the first velocity (which the IMU chain's velocity prior takes)."""
    config, dataset = sim
    link = lidar_imu_link(dataset)
    reference = dataset.ground_truth
    index = np.arange(0, 101, 3)  # 10 s of keyframes, 0.3 s apart
    T_world_imu = reference.poses[index] @ link.T_lidar_imu
    R_world_lidar0 = (config.road.T_world_body(np.array([0.0]))[0] @ config.T_body_lidar())[:3, :3]
    truth = R_world_lidar0.T @ [0, 0, -9.81]
    v_imu0 = R_world_lidar0.T @ config.road.velocity(np.array([0.0]))[0]  # the IMU is the body origin

    def angle_deg(g):
        return np.degrees(np.arccos(np.clip(np.dot(g, truth) / 9.81**2, -1, 1)))

    fit = gravity_from_positions(reference.stamps[index], T_world_imu, link.imu)
    assert angle_deg(fit.gravity) < 0.05
    assert np.linalg.norm(fit.velocity - v_imu0) < 0.05  # IMU noise and the unmodelled bias
    corrupted = T_world_imu.copy()
    corrupted[0, :3, 3] += [0.7, 0.0, 0.0]
    fit = gravity_from_positions(reference.stamps[index], corrupted, link.imu)
    assert angle_deg(fit.gravity) < 0.1
    assert np.linalg.norm(fit.velocity - v_imu0) < 0.1


def _ate(dataset, imu_factors: bool, tmp_path) -> float:
    from slam_app.config import load_config
    from slam_app.pipelines.lidar import run_mapping
    from slam_app.session import RunDirectory

    config = load_config()
    config.lidar.odometry = "kiss"  # (LOAM, the profile's choice here, is 0.003 m alone: nothing left to correct)
    config.loop.enabled = False  # only the IMU differs
    # KISS-ICP's own start (no searched first motion, point-to-point from the second scan):
    # its first registrations are 0.3-0.9 m short on this moving start, a lidar error to correct
    config.lidar.kiss_start.plane_scans = 0
    config.lidar.kiss_start.search_first_motion = False
    config.graph.imu_factors = imu_factors
    config.graph.with_imu.gravity_window_s = 5.0  # (the chain starts after 5 of the 12 s)
    run = RunDirectory.create(tmp_path / ("imu" if imu_factors else "lidar"))
    metrics = run_mapping(dataset, config, run)
    if imu_factors:  # gravity reported in the odometry world (the first lidar frame), against the truth
        R_world_lidar0 = dataset.ground_truth.poses[0, :3, :3]
        gravity = np.array(metrics["graph"]["imu"]["gravity_world"])
        assert np.linalg.norm(gravity - R_world_lidar0.T @ [0.0, 0.0, -9.81]) < 0.1, gravity
        assert np.abs(metrics["graph"]["imu"]["last_bias"]["gyro"]).max() < 0.01
    edges = [e for e in json.loads((run.path / "graph.json").read_text())["edges"] if e["kind"] == "imu"]
    assert len(edges) == (metrics["graph"]["imu_factors"] if imu_factors else 0)
    assert all(np.all(np.linalg.eigvalsh(np.array(e["information_rot_trans"])) > 0) for e in edges)
    return metrics["evaluation"]["ate"]["rmse"]


def test_imu_factors_lower_the_ate_of_lidar_odometry(sim, tmp_path):
    """The module's 12 s of the simulated drive, loop closure off, KISS-ICP started as kiss-icp
    starts (its first steps too short): its edges alone against the same edges with IMU factors
    from 5 s on (odometry information calibrated, graph.with_imu.odometry_effective_points).
    Measured 0.131 -> 0.062 m (20 s with the chain from 10 s: 0.102 -> 0.048 m; 30 s: 0.084 ->
    0.046 m). With the default start the lidar alone is 0.020 m here and the IMU adds 3 mm;
    bench/lidar_inertial_sim.py runs 95 s, loops on and off."""
    _, dataset = sim
    lidar_only = _ate(dataset, False, tmp_path)
    lidar_inertial = _ate(dataset, True, tmp_path)
    assert lidar_inertial < 0.7 * lidar_only


def test_batch_with_imu_and_a_loop_reaches_the_optimum(sim):
    """12 s of keyframes with odometry edges that drift (0.05 deg yaw and 1 % length per edge),
    the IMU chain and one true loop-like edge from the first to the last keyframe: the batch
    (GNC decides the loop, then LM) keeps the loop, lowers the graph error far below what GNC
    alone leaves (its LM stops short with IMU factors in the graph) and brings the keyframes
    closer to the truth than the drifting odometry."""
    from scipy.spatial.transform import Rotation

    from slam_app.graph.pose_graph import Edge

    _, dataset = sim
    link = lidar_imu_link(dataset)
    reference = dataset.ground_truth
    index = np.arange(0, 120, 3)
    truth = reference.poses[index]
    drift = np.eye(4)
    drift[:3, :3] = Rotation.from_euler("z", 0.05, degrees=True).as_matrix()
    information = np.diag([1e4] * 3 + [1e3] * 3)
    graph = PoseGraph(qr=True)
    chain = ImuChain(link, graph)
    keyframes, odometry = [], [truth[0]]
    for n, i in enumerate(index):
        if n:
            T_step = np.linalg.inv(truth[n - 1]) @ truth[n]
            T_step[:3, 3] *= 1.01
            odometry.append(odometry[-1] @ T_step @ drift)
        keyframes.append(Keyframe(n, int(i), float(reference.stamps[i]), odometry[-1], np.zeros((1, 3))))
        graph.add_node(n, keyframes[-1].stamp, odometry[-1])
        if n:
            graph.add_edge(Edge(n - 1, n, "odometry", np.linalg.inv(odometry[-2]) @ odometry[-1], information,
                                robust="cauchy", robust_param=3.0))
        chain.add(keyframes)
        graph.update()
    last = len(index) - 1
    graph.add_edge(Edge(0, last, "loop", np.linalg.inv(truth[0]) @ truth[last], information, robust="cauchy"))
    graph.update()
    gnc_only = graph.gnc_estimate(500)
    done: list[str] = []
    result = graph.optimize_batch(500, done.append)
    # the batch's steps, each logged and reported as it ends (a QR graph: no Cholesky pass)
    assert done == [step["step"] for step in graph.batch_steps[-2:]] == ["gnc", "lm_qr"]
    assert graph.batch_steps[-1]["error"] == pytest.approx(graph.error(result), rel=1e-6)
    assert all(e.accepted for e in graph.edges if e.kind == "loop")
    assert graph.error(result) < 0.5 * graph.error(gnc_only)  # measured: 3.2 against 118.6

    def position_rmse(poses):
        return np.sqrt(np.mean([np.sum((poses[k][:3, 3] - truth[k][:3, 3]) ** 2) for k in range(len(truth))]))

    assert position_rmse(result) < 0.5 * position_rmse(dict(enumerate(odometry)))
