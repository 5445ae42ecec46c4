"""The lidar-inertial IMU chain starts where the IMU does: keyframes recorded before the IMU
started, or before its last gap, stay lidar-only (the simulator's exact motion)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam_app.graph.imu_factors import ImuChain, LidarImu
from slam_app.graph.pose_graph import Edge, PoseGraph
from slam_app.imu.samples import ImuSamples
from slam_app.sim.sensors import ImuModel, simulate_imu
from slam_app.sim.world import RoadLoop
from slam_app.types import ImuBatch, ImuNoise, Keyframe

ROAD = RoadLoop(period_s=30.0)
MODEL = ImuModel()
NOISE = ImuNoise(MODEL.gyro_noise_density, MODEL.gyro_random_walk, MODEL.accel_noise_density,
                 MODEL.accel_random_walk, MODEL.rate_hz)


def _chain_over(imu: ImuBatch, until_s: float = 20.0, calibrated: bool = True) -> tuple[ImuChain, list[Keyframe]]:
    graph = PoseGraph(qr=True)
    chain = ImuChain(LidarImu(NOISE, np.eye(4), ImuSamples(imu), calibrated), graph, init_window_s=5.0)
    keyframes: list[Keyframe] = []
    for k, stamp in enumerate(np.arange(0.0, until_s, 0.5)):
        T = ROAD.T_world_body(np.array([stamp]))[0]
        keyframes.append(Keyframe(k, k, float(stamp), T, np.zeros((1, 3))))
        graph.add_node(k, float(stamp), T)
        chain.add(keyframes)
    return chain, keyframes


def _imu(keep) -> ImuBatch:
    samples = simulate_imu(ROAD, np.eye(3), 25.0, MODEL, np.random.default_rng(0), noise=False)
    selected = keep(samples["stamps"])
    return ImuBatch(samples["stamps"][selected], samples["gyro"][selected], samples["accel"][selected])


@pytest.mark.parametrize(("keep", "first_stamp", "skipped"), [
    (lambda t: t >= 3.2, 3.5, 0),  # the IMU starts after the lidar
    (lambda t: (t < 2.0) | (t >= 3.05), 3.5, 0),  # a gap of 1.05 s before the chain could start
    # a gap once it has: three steps without IMU factors (7.0-7.5 s would hold the 5.995 s sample
    # over its first 50 ms)
    (lambda t: (t < 6.0) | (t >= 7.05), 0.0, 3),
])
def test_the_chain_starts_at_the_first_keyframe_the_imu_covers(keep, first_stamp, skipped):
    chain, keyframes = _chain_over(_imu(keep))
    assert chain.first is not None and keyframes[chain.first].stamp == pytest.approx(first_stamp)
    assert chain.skipped == skipped and chain.factors == len(keyframes) - 1 - chain.first - skipped
    assert len(chain.gap_keyframes) == skipped  # each listed: the steps 6.0-6.5, 6.5-7.0, 7.0-7.5 s
    assert all(6.0 < keyframes[k].stamp <= 7.5 for k in chain.gap_keyframes)
    assert np.allclose(chain.gravity_world, [0.0, 0.0, -9.81], atol=0.05)


def test_no_chain_while_the_imu_has_not_started():
    chain, _ = _chain_over(_imu(lambda t: t >= 30.0), until_s=10.0)
    assert chain.first is None and chain.factors == 0


def test_a_calibrated_imu_keeps_its_clock_and_the_data_sheet_gyro_on_exact_motion():
    """The IMU's clock 30 ms ahead of the lidar's (a sample for time t stamped t + 0.03): the
    chain finds the offset against the keyframe rotations and reports it, but a calibrated IMU
    keeps its clock; the exact gyro's residual (only the keyframes' zero-order hold) leaves the
    data sheet's white noise as it is."""
    exact = _imu(lambda t: t >= 0.0)
    chain, keyframes = _chain_over(ImuBatch(exact.stamps + 0.03, exact.gyro, exact.accel))
    found = chain.calibration
    assert found["clock_offset_determined"] and abs(found["clock_offset_s"] - 0.03) < 0.003
    assert not found["clock_offset_applied"] and chain.clock_offset_s == 0.0
    assert found["gyro_noise_density_used"] < 3 * NOISE.gyro_noise_density


def test_an_uncalibrated_imu_gets_its_rotation_and_clock_from_the_lidar():
    """An IMU mounted 25 deg off the lidar's axes, its clock 30 ms ahead, given to the chain
    with no calibration (identity): the rotation and the offset come out of the window's
    keyframe rotations, and the chain then runs on them (gravity found in the lidar's world)."""
    exact = _imu(lambda t: t >= 0.0)
    R_imu_lidar = Rotation.from_rotvec(np.radians(25.0) * np.array([0.6, -0.3, 0.74]) / np.linalg.norm(
        [0.6, -0.3, 0.74])).as_matrix()
    mounted = ImuBatch(exact.stamps + 0.03, exact.gyro @ R_imu_lidar.T, exact.accel @ R_imu_lidar.T)
    chain, keyframes = _chain_over(mounted, calibrated=False)
    found = chain.calibration
    assert found["clock_offset_applied"] and abs(chain.clock_offset_s - 0.03) < 0.003, found
    estimated = np.array(found["R_imu_lidar"])
    # the road turns about its vertical only: the rotation about the axes it leaves unobserved
    # is held at the closed-form start; the vertical itself maps exactly
    up = np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(np.clip((estimated @ up) @ (R_imu_lidar @ up), -1, 1))) < 0.3
    assert np.allclose(chain.T_lidar_imu[:3, :3], estimated.T)
    assert chain.first is not None and chain.factors == len(keyframes) - 1 - chain.first


def _chain_with_odometry() -> ImuChain:
    """The IMU chain over exact motion, the keyframes tied by exact odometry edges (so that the
    whole graph is determinate: before the chain starts, the poses have nothing else)."""
    chain, keyframes = _chain_over(_imu(lambda t: t >= 0.0))
    for a, b in zip(keyframes, keyframes[1:]):
        chain.graph.add_edge(Edge(a.id, b.id, "odometry", np.linalg.inv(a.T_world_lidar) @ b.T_world_lidar,
                                  np.diag([1e4] * 3 + [1e3] * 3)))
    chain.graph.update()
    return chain


def test_the_imu_edges_carry_each_step_s_velocity_and_bias_joint_marginal():
    """The edges' state uncertainty is the velocity and bias's joint marginal in the whole graph:
    each edge is less certain than the preintegration noise alone makes it, by what that
    marginal adds."""
    import gtsam

    from slam_app.graph.factor_edges import imu_edges, velocity_bias_covariances

    chain = _chain_with_odometry()
    values = chain.graph.values()
    keyframes = [i for i, _, _ in chain.steps]
    assert len(keyframes) > 20
    joint = velocity_bias_covariances(gtsam.Marginals(chain.graph.full_graph(), values), keyframes)
    exported = chain.export_edges()
    np.testing.assert_allclose([e.information for e in exported],
                               [e.information for e in imu_edges(chain.steps, values, joint)], rtol=1e-12)
    for edge, alone in zip(exported, imu_edges(chain.steps, values, {})):
        wider = np.linalg.eigvalsh(alone.information - edge.information)
        assert wider.min() > -1e-9 * wider.max() and wider.max() > 1e-3 * np.abs(alone.information).max()


def test_imu_edges_fall_back_on_isam2_s_marginals_where_the_batch_calls_the_graph_indeterminate(monkeypatch):
    """Where gtsam's batch marginals fail (Cholesky on a graph that needs QR), the edges take
    iSAM2's per-variable marginals: nearly the edges the batch's per-variable marginals give (the
    joint marginal's cross term is left out), not edges without state uncertainty."""
    import gtsam
    from gtsam.symbol_shorthand import B, V
    from scipy.linalg import block_diag

    from slam_app.graph.factor_edges import imu_edges

    chain = _chain_with_odometry()
    values = chain.graph.values()
    batch = gtsam.Marginals(chain.graph.full_graph(), values)
    per_variable = {i: block_diag(batch.marginalCovariance(V(i)), batch.marginalCovariance(B(i)))
                    for i, _, _ in chain.steps}
    expected = imu_edges(chain.steps, values, per_variable)

    def indeterminate(*args):
        raise RuntimeError("Indeterminate linear system detected while working near variable 1")

    monkeypatch.setattr(gtsam, "Marginals", indeterminate)
    fallback = chain.export_edges()
    assert len(fallback) == len(expected)
    apart = [np.linalg.norm(a.information - b.information) / np.linalg.norm(b.information)
             for a, b in zip(fallback, expected)]
    assert max(apart) < 1e-2  # iSAM2's marginals are at its own linearisation point (0.6 % apart here)
