"""The lidar-inertial IMU chain starts where the IMU does: keyframes recorded before the IMU
started, or before its last gap, stay lidar-only (the simulator's exact motion)."""

from __future__ import annotations

import numpy as np
import pytest

from slam_app.graph.imu_factors import ImuChain, LidarImu
from slam_app.graph.pose_graph import PoseGraph
from slam_app.imu.samples import ImuSamples
from slam_app.sim.sensors import ImuModel, simulate_imu
from slam_app.sim.world import RoadLoop
from slam_app.types import ImuBatch, ImuNoise, Keyframe

ROAD = RoadLoop(period_s=30.0)
MODEL = ImuModel()
NOISE = ImuNoise(MODEL.gyro_noise_density, MODEL.gyro_random_walk, MODEL.accel_noise_density,
                 MODEL.accel_random_walk, MODEL.rate_hz)


def _chain_over(imu: ImuBatch, until_s: float = 20.0) -> tuple[ImuChain, list[Keyframe]]:
    graph = PoseGraph(qr=True)
    chain = ImuChain(LidarImu(NOISE, np.eye(4), ImuSamples(imu)), graph, init_window_s=5.0)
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
    (lambda t: (t < 6.0) | (t >= 7.05), 0.0, 2),  # a gap once it has: two steps without IMU factors
])
def test_the_chain_starts_at_the_first_keyframe_the_imu_covers(keep, first_stamp, skipped):
    chain, keyframes = _chain_over(_imu(keep))
    assert chain.first is not None and keyframes[chain.first].stamp == pytest.approx(first_stamp)
    assert chain.skipped == skipped and chain.factors == len(keyframes) - 1 - chain.first - skipped
    assert np.allclose(chain.gravity_world, [0.0, 0.0, -9.81], atol=0.05)


def test_no_chain_while_the_imu_has_not_started():
    chain, _ = _chain_over(_imu(lambda t: t >= 30.0), until_s=10.0)
    assert chain.first is None and chain.factors == 0
